"""Benchmark of the training loader (pipelines/data.py) against the raw shard reader, in the same run.

Prints one JSON object to stdout. `ours` is `make_loader(spec, batch_size=32)` iterated over one pass
of an embedded dataset (pairing t with t+k, normalization, padding, the condition tokens, collation
into torch tensors), for vision_grid 8 and 4. The floor iterates the same shards with
`Dataset.pipeline(decode=False)` and decodes the same members the loader decodes (each camera's
`.emb.npy`, state, action, action mask, meta.json, instruction), with no pairing, normalization or
collation. Both run in this process (num_workers=0) with one torch thread, as in a DataLoader worker;
the loader with 2 workers is reported beside. Goal: ours / floor >= 0.8 samples/s.
`grid4_stream` is grid 4 with the shards given as `pipe:cat` URLs, which the loader reads through webdataset's
tar stream (Python's tarfile parsing every header), as it read local shards too before note 80; the ratio
`scanner_over_stream` is what reading local shards with dustdata's ustar scanner buys.

    .venv/bin/python bench/bench_loader.py [--episodes N] [--frames T] [--reps R]
"""
from __future__ import annotations

import argparse
import datetime
import itertools
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from report import code_version, cpu_model, versions

from dustdata import stats
from dustdata.convert import run, synthetic
from dustdata.embed.run import embed
from dustdata.samples import decode_npy
from dustdata.shards.reader import Dataset
from dustdata.shards.writer import DatasetWriter
from pipelines.data import MixtureSpec, make_loader

EMBODIMENT = "franka_fr3_joint"
SIZE = (96, 96)
BATCH = 32
GOAL = 0.8


def make_dataset(root: Path, episodes: int, frames: int, shard_samples: int) -> Path:
    src = root / "src"
    with DatasetWriter(src, settings={"converter": "bench"}, max_shard_samples=shard_samples) as w:
        run(synthetic.sources(episodes), synthetic.reader(EMBODIMENT, frames, SIZE), w)
    stats.write(src, stats.compute(src))
    embed(src, root / "emb", embedder="tiny", workers=2)
    return root / "emb"


def floor(root: Path) -> int:
    ds = Dataset(root)
    wanted = [f"{c}.emb.npy" for c in ds.manifest["embedder"]["cameras"]] + ["state.npy", "action.npy",
                                                                               "action_mask.npy"]
    n = 0
    for raw in ds.pipeline(decode=False, split_by_node=False, split_by_worker=False):
        for m in wanted:
            decode_npy(raw[m])
        json.loads(raw["meta.json"])
        raw["instruction.txt"].decode()
        n += 1
    return n


def ours(spec: MixtureSpec, batches: int, workers: int) -> int:
    loader = make_loader(spec, batch_size=BATCH, num_workers=workers, seed=0)
    return sum(len(b["keys"]) for b in itertools.islice(loader, batches))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--frames", type=int, default=200, help="frames per episode (2 cameras each)")
    ap.add_argument("--shard-samples", type=int, default=1000)
    ap.add_argument("--reps", type=int, default=2, help="timed repetitions after one warm-up; the best counts")
    args = ap.parse_args()
    code = code_version()
    os.environ.setdefault("DUSTDATA_QUIET", "1")
    results = {}
    with tempfile.TemporaryDirectory(prefix="dust-bench-loader-") as tmp:
        t0 = time.perf_counter()
        root = make_dataset(Path(tmp), args.episodes, args.frames, args.shard_samples)
        setup_s = time.perf_counter() - t0
        torch.set_num_threads(1)  # after embedding: the loader's work, as in a DataLoader worker
        samples = Dataset(root).manifest["totals"]["samples"]
        batches = samples // BATCH
        specs = {g: MixtureSpec.from_config([{"path": str(root)}], vision_grid=g, max_text_tokens=16) for g in (8, 4)}
        piped = [f"pipe:cat {root / s['path']}" for s in Dataset(root).manifest["shards"]]
        stream = MixtureSpec.from_config([{"path": str(root), "shards": piped}], vision_grid=4, max_text_tokens=16)
        runs = {"floor": lambda: floor(root)}
        for g, spec in specs.items():
            runs[f"grid{g}"] = lambda spec=spec: ours(spec, batches, 0)
            runs[f"grid{g}_2workers"] = lambda spec=spec: ours(spec, batches, 2)
        runs["grid4_stream"] = lambda: ours(stream, batches, 0)
        times = {name: [] for name in runs}
        for i in range(args.reps + 1):  # alternate, so a slow spell of the machine hits all alike
            for name, fn in runs.items():
                t = time.perf_counter()
                n = fn()
                if i:
                    times[name].append(time.perf_counter() - t)
                assert n == (samples if name == "floor" else batches * BATCH), (name, n)
        rate = {name: (samples if name == "floor" else batches * BATCH) / min(t) for name, t in times.items()}
        for g, spec in specs.items():
            info, ratio = spec.info(), rate[f"grid{g}"] / rate["floor"]
            results[f"vision_grid_{g}"] = {
                "samples_per_s": rate[f"grid{g}"], "floor_samples_per_s": rate["floor"],
                "ratio": ratio, "goal": GOAL, "pass": ratio >= GOAL,
                "samples_per_s_2_workers": rate[f"grid{g}_2workers"],
                "batch": {"cond": [BATCH, info["N_c"], info["D_c"]], "future": [BATCH, info["N_v"], info["D_v"]]}}
        results["vision_grid_4"]["stream_samples_per_s"] = rate["grid4_stream"]
        results["vision_grid_4"]["scanner_over_stream"] = rate["grid4"] / rate["grid4_stream"]
        manifest = Dataset(root).manifest
    print(json.dumps({
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "cpu": cpu_model(),
                    "torch_threads": torch.get_num_threads()},
        "versions": versions("numpy", "torch", "webdataset"),
        "code": code,
        "params": {"embodiment": EMBODIMENT, "episodes": args.episodes, "frames": args.frames, "samples": samples,
                   "shards": len(manifest["shards"]), "bytes": manifest["totals"]["bytes"], "size": list(SIZE),
                   "embedder": "tiny (dim 64)", "cameras": manifest["embedder"]["cameras"], "batch_size": BATCH,
                   "batches": batches, "shuffle": "default (1000)", "reps": args.reps, "setup_s": setup_s,
                   "timing": "time.perf_counter; one warm-up; all runs alternate within each rep; best of reps"},
        "loader": results, "times_s": times,
        "floor": "Dataset.pipeline(decode=False) over the same shards + decode_npy of each camera's .emb.npy, "
                 "state, action and action_mask, json of meta.json, the instruction text; one process",
    }, indent=2))


if __name__ == "__main__":
    main()
