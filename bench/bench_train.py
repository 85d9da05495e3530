"""End-to-end training throughput: `dust` vs `groot_dit` through the real loader and trainer, same data.

  python bench/bench_train.py [--steps 60] [--data DIR ...]

Trains each model for --steps steps (batch 32, 2 DataLoader workers, preset small, vision_grid 4)
on the same embedded datasets (default: the DustBench robot data `make demo` writes, else a
synthetic franka set made here), alternating two rounds per model, and reports steps/s, the
ratio dust/groot_dit, and the data wait as a fraction of step time (goal <= 10% at batch 32 with
2 workers). Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from report import code_version, cpu_model, versions  # noqa: E402

DEMO = REPO / "out" / "demo" / "data" / "robot"


def synthetic(root: Path) -> Path:
    from dustdata import stats
    from dustdata.convert import run, synthetic as syn
    from dustdata.embed.run import embed
    from dustdata.embodiment import Embodiment
    from dustdata.shards.writer import DatasetWriter

    src = root / "src"
    with DatasetWriter(src, settings={"converter": "synthetic"}, max_shard_samples=200) as w:
        run(syn.sources(24, 0), syn.reader(Embodiment.resolve("franka_fr3_joint"), 100, (96, 96)), w)
    stats.write(src, stats.compute(src))
    embed(src, root / "emb", embedder="tiny")
    return root / "emb"


def one(model: str, data: list[Path], steps: int, out: Path) -> dict:
    from pipelines.config import load
    from pipelines.train import Trainer

    cfg = load(base={"out": str(out), "model": model, "preset": "small", "steps": steps, "batch_size": 32,
                     "num_workers": 2, "vision_grid": 4, "log_every": 10 ** 9, "ckpt_every": 10 ** 9,
                     "data": [{"path": str(p)} for p in data]})
    Trainer(cfg).fit()
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()][5:]   # past the warm-up
    step = statistics.median(r["step_time"] for r in rows)
    return {"steps_per_s": 1 / step, "data_wait_fraction": sum(r["data_time"] for r in rows) / sum(r["step_time"] for r in rows)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--data", type=Path, nargs="*", default=None)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = args.data or ([DEMO] if (DEMO / "manifest.json").exists() else [synthetic(tmp / "data")])
        runs = {"dust": [], "groot_dit": []}
        for r in range(2):
            for model in runs:
                runs[model].append(one(model, data, args.steps, tmp / f"{model}-{r}"))
    best = {m: max(rs, key=lambda x: x["steps_per_s"]) for m, rs in runs.items()}
    print(json.dumps({"bench": "train", "cpu": cpu_model(), "versions": versions("torch"), "code": code_version(),
                      "data": [str(d) for d in data], "steps": args.steps, "runs": runs, "best": best,
                      "ratio_dust_over_groot_step_time": best["groot_dit"]["steps_per_s"] / best["dust"]["steps_per_s"],
                      "goal_data_wait_fraction": "<= 0.10"}, indent=1))


if __name__ == "__main__":
    main()
