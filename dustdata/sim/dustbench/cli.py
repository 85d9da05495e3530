"""python -m dustdata.sim.dustbench record --out DIR --kind mcap|video|egodex [--tasks ...] [--embodiment ...]
   python -m dustdata.sim.dustbench privileged DATASET -o OUT   (ground-truth scene tokens by replay)

Writes --episodes expert demonstrations per task, seeds --seed .. --seed + episodes - 1, in
--workers processes, and the sidecars each converter wants:

  mcap    DIR/<task>_<seed>.mcap and DIR/topic_map.yaml (the embodiment's config):
            dustdata convert mcap DIR --config DIR/topic_map.yaml -o OUT
  video   DIR/<task>_<seed>.mp4 and DIR/instructions.csv:
            dustdata convert video DIR --instructions DIR/instructions.csv --fps 10 -o OUT
  egodex  DIR/dustbench/<task>/<seed>.hdf5 + .mp4 (the cartesian expert under a simulated hand):
            dustdata convert egodex DIR --fps 10 -o OUT

Demonstrations whose expert failed are not kept; the summary printed as JSON lists them.
"""
from __future__ import annotations

import argparse
import csv
import json
import multiprocessing
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from dustdata.sim.dustbench import record
from dustdata.sim.dustbench.robots import ROBOTS
from dustdata.sim.dustbench.tasks import TASKS

KINDS = ("mcap", "video", "egodex")
CONFIGS = Path(__file__).parent / "configs"


def target(out: Path, kind: str, task: str, seed: int) -> Path:
    if kind == "egodex":
        return out / "dustbench" / task / f"{seed}.hdf5"
    return out / f"{task}_{seed:05d}.{'mcap' if kind == 'mcap' else 'mp4'}"


def record_one(job: tuple) -> dict:
    """One demonstration (runs in a worker); the file is removed again if the expert failed."""
    out, kind, task, embodiment, seed, noise, image_size, disturb, calm_grip = job
    path = target(Path(out), kind, task, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "mcap":
        demo = record.record_demo_mcap(path, task, embodiment, seed, noise, image_size, disturb=disturb,
                                       calm_grip=calm_grip)
    elif kind == "video":
        demo = record.record_video(path, task, embodiment, seed, noise, image_size)
    else:
        demo = record.record_hand_egodex(path, task, seed, noise, image_size)
    if not demo.success:
        for p in (path, path.with_suffix(".mp4")) if kind == "egodex" else (path,):
            p.unlink(missing_ok=True)
    return {"task": task, "seed": seed, "path": str(path), "instruction": demo.instruction, "success": demo.success}


def write_instructions(path: Path, rows: dict[str, str]) -> None:
    """Add rows (file name -> instruction) to the CSV that `dustdata convert video --instructions` reads."""
    if path.is_file():
        with open(path, newline="") as f:
            rows = {row["path"]: row["instruction"] for row in csv.DictReader(f)} | rows
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["path", "instruction"])
        w.writerows(sorted(rows.items()))
    os.replace(tmp, path)


def _tasks(text: str) -> list[str]:
    names = list(TASKS) if text == "all" else [t for t in text.split(",") if t]
    unknown = [t for t in names if t not in TASKS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown task(s) {', '.join(unknown) or '(none)'}; have {', '.join(TASKS)}")
    return names


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dustdata.sim.dustbench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="verb", required=True)
    r = sub.add_parser("record", help="write expert demonstrations as MCAP, MP4 or EgoDex files",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("--out", required=True, type=Path)
    r.add_argument("--kind", choices=KINDS, required=True)
    r.add_argument("--tasks", type=_tasks, default=list(TASKS), help="comma-separated, or all (default)")
    r.add_argument("--embodiment", choices=list(ROBOTS), default="dustbench_cartesian",
                   help="the robot (egodex always records the cartesian expert under the hand)")
    r.add_argument("--episodes", type=int, default=10, help="per task (default %(default)s)")
    r.add_argument("--seed", type=int, default=0, help="first seed (default %(default)s)")
    r.add_argument("--noise", type=float, default=record.NOISE, help="expert action noise, m (default %(default)s)")
    r.add_argument("--disturb", type=float, default=0.0, metavar="M",
                   help="mcap: push the robot off the expert's path by kicks of std M metres while the logs keep "
                   "the expert's commands (DART-style recoveries; default 0: none)")
    r.add_argument("--calm-grip", action="store_true",
                   help="with --disturb: no new kick while the gripper closes or opens, so that the grasps and "
                   "releases are the expert's own and only the moves between them show recoveries")
    r.add_argument("--image-size", type=int, default=96, help="camera images are N x N (default %(default)s)")
    r.add_argument("--workers", type=int, default=1)
    v = sub.add_parser("privileged", help="the dataset again, with each sample's ground-truth scene tokens",
                       description="Replay every episode of a converted DustBench MCAP dataset in the simulator "
                       "and write the dataset again into OUT with {key}.privileged.npy per sample (object poses, "
                       "kinds and roles: the privileged-ceiling condition, `condition = \"privileged\"` in a "
                       "training config). A recording that does not replay is refused with its episode and step.")
    v.add_argument("dataset", type=Path, help="an embedded dataset converted from `record --kind mcap` logs")
    v.add_argument("-o", "--out", type=Path, required=True, help="a new folder")
    v.add_argument("--binding", action="store_true", help="each object's colour instead of its role, and a last "
                   "token with the instruction's named colours: only the instruction's binding left to learn")
    v.add_argument("--binding-text", action="store_true", help="as --binding, with the instruction as the text "
                   "model's token states (MiniLM, as a vision policy reads it) instead of the named colours")
    v.add_argument("--binding-words", action="store_true", help="as --binding-text, with each word of the "
                   "instruction as a one-hot of the task vocabulary and of its place (a learned word embedding's view)")
    args = p.parse_args(argv)
    if args.verb == "privileged":
        if args.binding + args.binding_text + args.binding_words > 1:
            p.error("--binding, --binding-text and --binding-words are three layouts: choose one")
        return _privileged(args.dataset, args.out,
                           "text" if args.binding_text else "words" if args.binding_words else args.binding)
    if args.episodes < 1 or args.workers < 1:
        p.error("--episodes and --workers must be >= 1")
    if args.disturb < 0 or (args.disturb > 0 and args.kind != "mcap"):
        p.error(f"--disturb must be >= 0, and only with --kind mcap (a log with commands), got {args.disturb}")
    if args.calm_grip and not args.disturb > 0:
        p.error("--calm-grip only with --disturb M > 0 (it keeps the kicks off the gripper's changes)")
    if args.image_size < 16 or args.image_size % 2:
        p.error(f"--image-size must be even and >= 16 (video encoders want even sizes), got {args.image_size}")
    config = CONFIGS / f"{args.embodiment}.yaml"
    topic_map = args.out / "topic_map.yaml"
    if args.kind == "mcap" and topic_map.is_file() and topic_map.read_text() != config.read_text():
        p.error(f"{topic_map}: {args.out} holds recordings of another embodiment; use another --out")
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = [(str(args.out), args.kind, task, args.embodiment, args.seed + i, args.noise, args.image_size, args.disturb,
             args.calm_grip)
            for task in args.tasks for i in range(args.episodes)]
    if args.workers == 1:
        results = [record_one(j) for j in jobs]
    else:  # spawned, not forked: each worker makes its own GL context
        with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            results = list(pool.map(record_one, jobs))
    kept = [res for res in results if res["success"]]
    if args.kind == "mcap":
        shutil.copyfile(config, topic_map)
    if args.kind == "video":
        write_instructions(args.out / "instructions.csv", {Path(res["path"]).name: res["instruction"] for res in kept})
    summary = {"kind": args.kind, "embodiment": "dustbench_cartesian" if args.kind == "egodex" else args.embodiment,
               "out": str(args.out), "written": len(kept),
               "failed": [{"task": res["task"], "seed": res["seed"]} for res in results if not res["success"]]}
    print(json.dumps(summary))
    return 0


def _privileged(dataset: Path, out: Path, binding: bool | str = False) -> int:
    import sys

    from dustdata.shards.manifest import DatasetError
    from dustdata.sim.dustbench.privileged import PrivilegedError, annotate

    try:
        m = annotate(dataset, out, binding)
    except (PrivilegedError, DatasetError) as exc:
        print(f"dustbench privileged: error: {exc}", file=sys.stderr)
        return 2
    info = {k: (len(v) if k == "features" else v) for k, v in m["privileged"].items()}   # the names are in the manifest
    print(json.dumps({"out": str(out), "samples": m["totals"]["samples"], "privileged": info}))
    return 0
