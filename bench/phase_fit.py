"""How well a trained policy fits recorded demos open loop, by task and by phase of the episode.

  python bench/phase_fit.py RUN --data out/demo/data/robot --per-task 200 --bins 4,14,22
  python bench/phase_fit.py RUN --data out/demo/data/robot --tasks pick_place_bowl,stack_cube --out fit.json

Each drawn sample's chunk is sampled with 4 denoising steps (the evaluation's default) and scored against the
recorded chunk: the normalized squared error per action value (the loss's units), summed per (task, phase)
and divided by the values there. Beside it (`other_frames`) the same with the sample's frames taken from the
next sample of the batch (its frame tokens, its pixels for a learned or patch encoder, its whole scene for a
privileged run; the loader fills a batch from a block of a few shards, so that is mostly another episode of the
same task): the ratio says how much the policy reads its frames in that phase. `per_dim` splits the own
frames' error over the action's dimensions (for the DustBench gantry: x, y, z, gripper), and `sign_wrong` gives,
for each binary dim (a gripper command, -1 or 1 normalized), the share of its values sampled on the wrong side of
0: the command the robot would execute wrong (a squared error of 0.25 there can be a timing miss or a hedge).

A task is an episode's uid without its trailing index and hash (a DustBench recording's `<task>_<index>_<hash>`);
a phase is the sample's control step in its episode, cut at --bins (4,14,22: the first 4 steps, 4-13, 14-21,
22 on). The samples come from the run's own mixture settings over --data (shuffled, seed --seed), the first
--per-task of each task the stream gives (the stream reads whole shards, and a shard holds one task's episodes,
so a plain count would score the few tasks of its first shards); the actions are normalized with the run's own
statistics (its checkpoint's), whatever the data's stats.json says. On the run's training data this measures the
fit and on held-out demos the generalization. `bench/diagnose.py`'s
open-loop stage is the same measure pooled over every sample. Out: JSON on stdout (and --out).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from pathlib import Path

UID_TASK = re.compile(r"^(.*?)_\d+(?:_[0-9a-f]+)?$")


def episode_task(uid: str) -> str:
    """An episode's task: its uid without the trailing index and hash (`<task>_<index>_<hash>`)."""
    m = UID_TASK.match(uid)
    return m.group(1) if m else uid


def task_of(key: str) -> str:
    """A sample key's task (its episode's)."""
    from dustdata.samples import episode_of

    return episode_task(episode_of(key))


def ensure_relative_stats(root: Path) -> None:
    """Recompute a dataset's stats if they lack the relative action frame's (stats from before it existed)."""
    from dustdata import stats

    if not all("action_relative" in e for e in json.loads((root / "stats.json").read_text())["embodiments"].values()):
        stats.write(root, stats.compute(root))


def chunk_errors(run: Path, data: Path, seed: int = 3, keep=None):
    """Per batch of the run's mixture over `data` (32 samples, shuffled with `seed`), the rows `keep(key)` allows
    (default all): {"keys", "t", "own", "other", "values", "flips", "binary"}; own and other [B, D] are the summed
    squared differences over the chunk's steps of a 4-step sampled chunk against the recorded one (normalized
    units), with the sample's frames and with the next sample's; values [B, D] the recorded values they cover;
    flips [B, D] how many of a binary dim's values (a gripper command) the own chunk has on the wrong side of 0,
    binary [B, D] which dims are binary. None for a batch with fewer than two rows kept. Endless: the caller
    stops."""
    import torch

    from pipelines.config import TrainConfig
    from pipelines.data import make_loader
    from pipelines.policy import Policy
    from pipelines.train import mixture_spec

    cfg = TrainConfig(**json.loads((run / "run.json").read_text())["config"])
    cfg.frame_shift = 0   # the frames as the policy sees them at evaluation, not augmented
    if cfg.action_frame == "relative":
        ensure_relative_stats(data)
    policy = Policy.load(run)
    # normalized with the run's own statistics, not the data's: on held-out demos those differ a little, and the
    # policy's units are its training data's
    spec = dataclasses.replace(mixture_spec(cfg, [{"path": str(data)}]), normalizer=policy.normalizer)
    lay = spec.layout
    rows = lay.tokens if lay.scene is not None else len(lay.cameras) * lay.frame_tokens
    model = policy.model
    ids = {e["id"]: e for e in spec.normalizer.embodiments.values()}
    binary = torch.zeros(max(ids) + 1, spec.action_dim, dtype=torch.bool)
    for i, e in ids.items():
        norm = e["action"]["norm"]
        binary[i, :len(norm)] = torch.tensor([n == "binary" for n in norm], dtype=torch.bool)
    with torch.no_grad():
        for batch in make_loader(spec, 32, num_workers=0, seed=seed):
            if keep is not None:
                idx = [i for i, k in enumerate(batch["keys"]) if keep(k)]
                if len(idx) < 2:   # the roll needs another sample
                    yield None
                    continue
                it = torch.tensor(idx)
                batch = {k: (v[it] if torch.is_tensor(v) else [v[i] for i in idx]) for k, v in batch.items()}
            errs, flips = [], None
            for other in (False, True):
                b = dict(batch)
                if other:
                    if "pixels" in b:
                        b["pixels"] = b["pixels"].roll(1, 0)
                    else:
                        for key in ("cond", "cond_mask"):
                            b[key] = torch.cat([b[key][:, :rows].roll(1, 0), b[key][:, rows:]], 1)
                a = model.sample(b, steps=4, generator=torch.Generator().manual_seed(0))["action"]
                m = b["action_mask"].float()
                errs.append((((a - b["action"]) ** 2) * m).sum(1))
                if flips is None:
                    flips = (((a > 0) != (b["action"] > 0)).float() * m).sum(1)
            bin_ = binary[batch["embodiment"]]
            yield {"keys": batch["keys"], "t": batch["t"].tolist(), "own": errs[0], "other": errs[1],
                   "values": batch["action_mask"].float().sum(1), "flips": flips * bin_, "binary": bin_}


def phase_of(t: int, bins: list[int]) -> str:
    edges = [0, *bins]
    for lo, hi in zip(edges, bins):
        if t < hi:
            return f"t{lo}-{hi - 1}"
    return f"t{bins[-1]}+"


def measure(run: Path, data: Path, per_task: int = 200, bins=(4, 14, 22), tasks=None, seed: int = 7) -> dict:
    import torch

    from dustdata.shards.manifest import read_episodes

    bins = sorted(int(b) for b in bins)
    present = {episode_task(e["uid"]) for e in read_episodes(data)}
    wanted = present if not tasks else present & set(tasks)
    kept = dict.fromkeys(wanted, 0)

    def keep(key: str) -> bool:
        task = task_of(key)
        if kept.get(task, per_task) >= per_task:
            return False
        kept[task] += 1
        return True

    total = json.loads((data / "manifest.json").read_text())["totals"]["samples"]
    acc: dict = {}
    for scanned, got in enumerate(chunk_errors(run, data, seed=seed, keep=keep)):
        if got is not None:
            for i, (k, t) in enumerate(zip(got["keys"], got["t"])):
                for group in ((task_of(k), phase_of(t, bins)), (task_of(k), "all"), ("all", phase_of(t, bins)),
                              ("all", "all")):
                    if group not in acc:
                        acc[group] = {"n": 0, "other": 0.0, **{name: torch.zeros_like(got["own"][i])
                                                                for name in ("own", "values", "flips", "binary")}}
                    a = acc[group]
                    a["n"] += 1
                    a["other"] += float(got["other"][i].sum())
                    for name in ("own", "values", "flips"):
                        a[name] += got[name][i]
                    a["binary"] += got["values"][i] * got["binary"][i]
        # every task has its quota, or the stream has been through the data once (a task with fewer samples)
        if not wanted or min(kept.values()) >= per_task or (scanned + 1) * 32 >= max(1.5 * total,
                                                                                      2 * per_task * len(wanted)):
            break
    seen = acc.get(("all", "all"), {"n": 0})["n"]
    out: dict = {"run": str(run), "data": str(data), "samples": seen, "per_task": per_task, "bins": bins, "fit": {}}
    for (task, phase), a in sorted(acc.items(), key=lambda kv: (kv[0][0] == "all", kv[0])):
        n = float(a["values"].sum())
        if n == 0:
            continue
        own = float(a["own"].sum()) / n
        per_dim = (a["own"] / a["values"].clamp_min(1)).tolist()
        out["fit"].setdefault(task, {})[phase] = {
            "samples": a["n"], "values": int(n), "own_frames": round(own, 5), "other_frames": round(a["other"] / n, 5),
            "ratio": round(a["other"] / n / own, 3) if own > 0 else None,
            "per_dim": [round(x, 5) for x, v in zip(per_dim, a["values"].tolist()) if v > 0],
            # of each binary dim's values (a gripper command), the share sampled on the wrong side: open for closed
            "sign_wrong": [round(f / b, 4) for f, b in zip(a["flips"].tolist(), a["binary"].tolist()) if b > 0]}
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("run", type=Path, help="a training run (its latest checkpoint)")
    p.add_argument("--data", type=Path, required=True, help="an embedded dataset folder (its demos are scored)")
    p.add_argument("--per-task", type=int, default=200, help="samples scored per task (default 200)")
    p.add_argument("--bins", default="4,14,22", help="control steps where a phase ends (default 4,14,22)")
    p.add_argument("--tasks", default="", help="comma-separated tasks to score alone (default: every task)")
    p.add_argument("--seed", type=int, default=7, help="the loader's shuffle seed (default 7)")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    args = p.parse_args()
    try:
        bins = [int(b) for b in args.bins.split(",") if b]
    except ValueError:
        p.error(f"--bins: comma-separated whole numbers, got {args.bins!r}")
    if not bins or any(b <= 0 for b in bins) or len(set(bins)) != len(bins):
        p.error(f"--bins: distinct control steps > 0, got {args.bins!r}")
    if not (args.run / "run.json").is_file():
        p.error(f"{args.run}: not a training run (no run.json)")
    if not (args.data / "manifest.json").is_file():
        p.error(f"{args.data}: not a dataset folder (no manifest.json)")
    tasks = {t for t in args.tasks.split(",") if t} or None
    if args.per_task < 2:
        p.error(f"--per-task: at least 2 samples, got {args.per_task}")
    res = measure(args.run, args.data, args.per_task, bins, tasks, args.seed)
    if tasks and not res["fit"]:
        p.error(f"no sample of {', '.join(sorted(tasks))} in {args.data}")
    text = json.dumps(res, indent=1)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    raise SystemExit(main())
