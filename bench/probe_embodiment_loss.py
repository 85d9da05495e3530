"""How well does each trained run fit each embodiment's actions? The action flow loss per embodiment.

  python bench/probe_embodiment_loss.py RUN [RUN ...] [--batches 60] [--seed 123] [--swap TRAIN=HELD_OUT]

A run's logged action loss averages over its mixture, so a joint run (robot + arm + human hands) and
a robot-only run cannot be compared on it. This re-reads each run's own mixture (its run.json: the
same datasets, weights and condition layout), keeps the rows of each embodiment, and evaluates the
final checkpoint's action flow-matching loss on them with a fixed generator (the same tau and noise
draws per row count for every run). It also counts how many samples of each embodiment the run saw in
training (steps x batch x the embodiment's share of the mixture). `--swap out/demo/data/robot=
out/demo/data/robot_few` reads other demos of the same embodiment in that entry's place (same weight
and layout), so the loss is held out rather than a fit to the training demos. JSON out.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="run folders written by `dustdata train`")
    p.add_argument("--batches", type=int, default=60, help="batches of the run's own mixture read per run")
    p.add_argument("--seed", type=int, default=123, help="of the loader and of the tau/noise draws")
    p.add_argument("--swap", action="append", default=[], metavar="TRAIN=OTHER",
                   help="read dataset OTHER in place of the mixture entry TRAIN (e.g. held-out demos); repeatable")
    args = p.parse_args()
    swaps = dict(s.split("=", 1) for s in args.swap)
    sys.path.insert(0, str(REPO))
    sys.path.insert(0, str(REPO / "bench"))
    import torch

    from dust_model import DustConfig, build
    from pipelines import checkpoint
    from pipelines.config import load as load_config
    from pipelines.data import make_loader
    from pipelines.train import mixture_spec
    from report import cpu_model

    torch.set_num_threads(2)
    out: dict = {"bench": "probe_embodiment_loss", "cpu": cpu_model(), "batches": args.batches, "swap": swaps,
                 "runs": {}}
    for run in args.runs:
        cfg = load_config(base=json.loads((run / "run.json").read_text())["config"])
        spec = mixture_spec(cfg, [dict(e, path=swaps.get(e["path"], e["path"])) for e in cfg.data])
        ckpt = checkpoint.resolve(run)
        meta = checkpoint.load_meta(ckpt)
        model = build(meta["model"], DustConfig.from_dict(meta["model_config"])).eval()
        model.load_state_dict(checkpoint.load_weights(ckpt))
        names = {e["id"]: n for n, e in spec.info()["embodiments"].items()}
        weights = [s.weight for s in spec.sources]
        share = {}   # an entry's weight split evenly between its datasets (each entry here has one)
        for s, w in zip(spec.sources, weights):
            for d in s.datasets:
                for n in d.embodiments:
                    share[n] = share.get(n, 0.0) + w / sum(weights) / len(s.datasets)
        sums: dict[str, list[float]] = {}
        gen = torch.Generator().manual_seed(args.seed)
        loader = make_loader(spec, cfg.batch_size, num_workers=0, seed=args.seed)
        with torch.no_grad():
            for _, batch in zip(range(args.batches), loader):
                for eid in batch["embodiment"].unique().tolist():
                    rows = batch["embodiment"] == eid
                    if not bool(batch["action_mask"][rows].any()):
                        continue                                   # action-free rows (video) have no action loss
                    sub = {k: v[rows] if torch.is_tensor(v) and v.shape[:1] == rows.shape else v
                           for k, v in batch.items() if k != "keys"}
                    _, parts = model.loss(sub, generator=gen)
                    acc = sums.setdefault(names[eid], [0.0, 0])
                    acc[0] += float(parts["action"]) * int(rows.sum())
                    acc[1] += int(rows.sum())
        out["runs"][run.name] = {
            "model": meta["model"], "checkpoint": ckpt.name,
            "embodiments": {n: {"action_loss": round(s / c, 4), "rows": c,
                                "samples_seen_in_training": round(cfg.steps * cfg.batch_size * share.get(n, 0))}
                            for n, (s, c) in sorted(sums.items())}}
        print(f"{run.name}: " + ", ".join(f"{n} {v['action_loss']}" for n, v in
                                        out["runs"][run.name]["embodiments"].items()), file=sys.stderr)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
