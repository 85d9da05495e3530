"""`dustdata demo [--out DIR] [--quick]`: the whole toolkit on DustBench, end to end, on this machine.

  1. record   expert demos of the cartesian robot as ROS 2 MCAP logs, action-free rollouts of the arm
              as MP4, and a simulated human hand doing the tasks as EgoDex HDF5 + MP4
  2. convert  each with its converter (`dustdata convert mcap | video | egodex`), then validate
  3. stats + embed (the offline tiny tower) + validate
  4. train    one joint run (actions + world model) from scratch on the robot's demos; the arm's video
              and the human hand are recorded and converted, but neither a video-pretrained start nor
              the hand's rows added to the batch helped this policy (notes 74-75), so they are not
              trained on
  5. eval     closed loop on DustBench through `Policy.act`
  6. report   DIR/report.md: the success table, the loss curves, a contact sheet

Every stage is a real command a user would run (they are printed), and finished stages are kept:
a re-run resumes. `--quick` shrinks everything to a smoke test (a few minutes); it checks that
each stage produced valid output, not that the policy is any good.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from dustdata.cli import main as dustdata
from dustdata.sim.dustbench import TASKS
from dustdata.sim.dustbench import cli as bench_cli
from pipelines.machine import cpu_model

ROBOT, VIDEO_ROBOT = "dustbench_cartesian", "dustbench_arm"


@dataclass(frozen=True)
class Sizes:
    tasks: tuple[str, ...]
    robot_episodes: int          # per task
    video_episodes: int
    human_episodes: int
    preset: str
    finetune_steps: int
    batch_size: int
    eval_episodes: int           # per task
    workers: int = 2


FULL = Sizes(tuple(TASKS), robot_episodes=200, video_episodes=25, human_episodes=10, preset="small",
             finetune_steps=4500, batch_size=32, eval_episodes=10)
QUICK = Sizes(("press_button", "open_drawer"), robot_episodes=2, video_episodes=2, human_episodes=1, preset="tiny",
              finetune_steps=6, batch_size=8, eval_episodes=1)


def step(argv: list[str], fn=dustdata) -> None:
    print(f"\n$ {'dustdata' if fn is dustdata else 'python -m dustdata.sim.dustbench'} {' '.join(argv)}", flush=True)
    code = fn(argv)
    if code:
        raise SystemExit(f"demo: the step above failed (exit {code})")


@dataclass(frozen=True)
class Source:
    kind: str          # mcap | video | egodex
    embodiment: str    # the robot that acts (egodex: the cartesian expert under the simulated hand)
    episodes: int      # per task
    seed: int          # first seed; sources never share seeds


def sources(s: Sizes) -> dict[str, Source]:
    return {"robot": Source("mcap", ROBOT, s.robot_episodes, 0),
            "video": Source("video", VIDEO_ROBOT, s.video_episodes, 10_000),
            "human": Source("egodex", ROBOT, s.human_episodes, 20_000)}


def record(logs: Path, name: str, src: Source, s: Sizes) -> Path:
    if not (logs / f"{name}.done").exists():
        shutil.rmtree(logs / name, ignore_errors=True)
        step(["record", "--out", str(logs / name), "--kind", src.kind, "--tasks", ",".join(s.tasks), "--embodiment",
              src.embodiment, "--episodes", str(src.episodes), "--seed", str(src.seed), "--workers", str(s.workers)],
             bench_cli.main)
        (logs / f"{name}.done").touch()
    return logs / name


def convert_argv(kind: str, logs: Path) -> list[str]:
    if kind == "mcap":
        return ["convert", "mcap", str(logs), "--config", str(logs / "topic_map.yaml")]
    if kind == "video":
        return ["convert", "video", str(logs), "--instructions", str(logs / "instructions.csv"), "--fps", "10",
                "--resize", "96x96", "--camera", "side", "--k", "8"]
    return ["convert", "egodex", str(logs), "--fps", "10", "--resize", "96x96", "--k", "8"]


def prepare(out: Path, s: Sizes, srcs: dict[str, Source] | None = None) -> dict[str, Path]:
    """Record, convert, validate, stats and embed each source: -> name -> embedded dataset folder."""
    done = {}
    for name, src in (srcs or sources(s)).items():
        raw, emb = out / "data" / f"{name}-raw", out / "data" / name
        if not (emb / "manifest.json").exists():
            logs = record(out / "logs", name, src, s)
            # several shards per dataset, so that loader workers and ranks read different ones
            step(convert_argv(src.kind, logs) + ["-o", str(raw), "--workers", str(s.workers), "--overwrite",
                                                 "--max-shard-samples", "400"])
            step(["validate", str(raw)])
            step(["stats", str(raw)])
            step(["embed", str(raw), "-o", str(emb), "--workers", "2"])
            step(["validate", str(emb)])
        done[name] = emb
    return done


CONFIGS = Path(__file__).parent / "configs"


def train(out: Path, s: Sizes, data: dict[str, Path]) -> dict[str, Path]:
    """The shipped demo config (pipelines/configs/demo_joint.toml), pointed at this demo's folders and sizes.

    One run from scratch on the robot's demos. The video-only pretraining stage (demo_pretrain.toml,
    `init_from`) and action-free mixture entries (`actions = false`) stay real options for a user's rig,
    but on this data the video-pretrained start cost the policy more than half its successes, and
    neither the hand as an action-free entry nor its rows added on top of the robot's batch did better
    than the robot alone (whose seeds spread 20-38% at 3000 steps; bench/diagnosis_notes.md notes 74-76),
    so the demo converts and validates them and trains on the robot alone, for 4500 steps (note 76:
    46.7% over two seeds, against 27.8% over three at 3000)."""
    run = out / "runs" / "finetune"
    if not (run / "summary.json").exists():
        sets = [f"out={str(run)!r}", f"steps={s.finetune_steps}", f"preset={s.preset!r}", f"batch_size={s.batch_size}",
                f"num_workers={min(s.workers, 2)}", f"data.0.path={str(data['robot'])!r}",
                f"data.1.path={str(data['robot'])!r}",
                *(["log_every=2"] if s is QUICK else [])]
        step(["train", str(CONFIGS / "demo_joint.toml"), "--resume", *[a for x in sets for a in ("--set", x)]])
    return {"finetune": run}


def evaluate(out: Path, s: Sizes, run: Path) -> dict:
    results = out / "eval" / "results.json"
    if not results.exists():
        step(["eval", str(run), "--bench", "dustbench", "--embodiment", ROBOT, "--tasks", ",".join(s.tasks),
              "--episodes", str(s.eval_episodes), "--workers", str(s.workers), "--out", str(out / "eval"),
              "--video", "1" if s is FULL else "0"])
    return json.loads(results.read_text())


def report(out: Path, s: Sizes, data: dict[str, Path], runs: dict[str, Path], seconds: dict[str, float]) -> Path:
    step(["inspect", str(data["robot"]), "--png", str(out / "contact_sheet.png")])
    counts = {n: json.loads((p / "manifest.json").read_text()) for n, p in data.items()}
    table = (out / "eval" / "results.md").read_text()
    finals = {n: json.loads((r / "metrics.jsonl").read_text().splitlines()[-1]) for n, r in runs.items()}
    lines = [
        "# DustBench demo report", "",
        f"{'Quick smoke run' if s is QUICK else 'Full demo'}: {len(s.tasks)} tasks, preset `{s.preset}`, "
        f"{time.strftime('%Y-%m-%d %H:%M')}, {sum(seconds.values()) / 60:.1f} min on this machine ({cpu_model()}; "
        f"{', '.join(f'{n} {v / 60:.1f}' for n, v in seconds.items())} min; a stage kept from an earlier run "
        "counts ~0).", "",
        "## Data", "", "| dataset | episodes | samples | embodiment |", "|---|---|---|---|",
        *[f"| {n} | {sum(x['episodes'] for x in m['shards'])} | {sum(x['samples'] for x in m['shards'])} | "
          f"{', '.join(m['embodiments'])} |" for n, m in counts.items()], "",
        "## Training", "",
        *[f"- {n}: {f['step']} steps, final loss {f['loss']:.4f} "
          f"({', '.join(f'{k[5:]} {v:.4f}' for k, v in f.items() if k.startswith('loss_'))}); "
          f"curves: ![{n}](runs/{n}/loss.png)" for n, f in finals.items()], "",
        "## Closed-loop success (finetuned policy, 95% Wilson intervals)", "", table, "",
        "## Contact sheet of the robot dataset", "", "![contact sheet](contact_sheet.png)", "",
    ]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def run(out: Path, quick: bool) -> int:
    s, t0 = (QUICK if quick else FULL), time.time()
    out.mkdir(parents=True, exist_ok=True)
    seconds = {}

    def timed(name: str, fn, *args):
        t = time.time()
        result = fn(*args)
        seconds[name] = time.time() - t
        return result

    data = timed("data", prepare, out, s)
    runs = timed("train", train, out, s, data)
    timed("eval", evaluate, out, s, runs["finetune"])
    path = report(out, s, data, runs, seconds)
    print(f"\ndemo done in {(time.time() - t0) / 60:.1f} min: {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dustdata demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default %(default)s)")
    p.add_argument("--quick", action="store_true", help="tiny sizes: a smoke test of every stage")
    args = p.parse_args(argv)
    return run(args.out, args.quick)


if __name__ == "__main__":
    sys.exit(main())
