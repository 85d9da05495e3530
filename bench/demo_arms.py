"""The demo's config and its one-change variants, trained and evaluated on the demo's recorded data.

  python bench/demo_arms.py --data out/demo/data --out out/demo_arms --arms demo,human --seeds 0,1
  python bench/demo_arms.py --out out/demo_arms --report-only

`make demo` trains one config (pipelines/configs/demo_joint.toml) on one seed. Whether a change to its
mixture helps the policy is a comparison of closed-loop success between arms on the same recorded data,
over several seeds, with each arm one change away from the demo's config (ARMS below; the shipped config
trains the robot alone, and the arms add the other recorded data to it in the ways measured in notes 73-75).
Each (arm, seed) trains with `dustdata train` (its config is written beside the run as DIR/ARM_sSEED.toml) and is
evaluated with `dustdata eval` on the demo's tasks and episodes; finished runs and evaluations are kept, so a re-run
resumes. An arm that keeps an EMA of the weights is evaluated with it and, on the same episodes, with its raw
weights (DIR/ARM_sSEED.eval_raw), and the summary pairs the two. Out: DIR/summary.json and DIR/summary.md
(per-task successes per seed, each arm's pooled success with its 95% Wilson interval, its training time and its
training action loss), and the JSON on stdout.
--data is the demo's `out/demo/data` (`python -m pipelines.demo` records it; robot, human, video).
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "pipelines" / "configs" / "demo_joint.toml"


def robot_path(raw: dict) -> str:
    return next(e["path"] for e in raw["data"] if e["path"].rstrip("/").endswith("robot"))


def with_free(raw: dict, name: str, half: bool = True) -> dict:
    """`name` (a dataset beside the robot's, or "robot" itself) as an action-free entry of weight 1; with `half`
    the starts entry raised to keep half of every batch (robot 3, `name` 1, starts 4: the demo's mixture until
    note 75, whose action rows are then 12 later steps and 16 first steps of 32, against 16 and 16 without it)."""
    path = robot_path(raw) if name == "robot" else str(Path(robot_path(raw)).parent / name)
    raw["data"].insert(1, {"path": path, "weight": 1.0, "actions": False})
    for e in raw["data"]:
        if "starts" in e and half:
            e["weight"] = sum(x["weight"] for x in raw["data"] if "starts" not in x)
    return raw


def with_video(raw: dict) -> dict:
    """The arm's video appended as a further action-free entry of weight 1 (the starts entry unchanged)."""
    raw["data"].append({"path": str(Path(robot_path(raw)).parent / "video"), "weight": 1.0, "actions": False})
    return raw


def action_rows_kept(raw: dict) -> dict:
    """Each action-free entry's rows added to the batch instead of taking action rows' places: 4 more rows
    per such entry (batch 36 with the hand alone), each entry at 4 of them, so that the action rows stay
    32 of a batch on average (`human`: 28 of 32)."""
    free = [e for e in raw["data"] if e.get("actions") is False]
    acting = sum(e["weight"] for e in raw["data"] if e.get("actions") is not False)
    raw["batch_size"] = 32 + 4 * len(free)
    for e in free:
        e["weight"] = acting / 8
    return raw


def detached(raw: dict) -> dict:
    """arch.free_cond_grad = false: the action-free rows' world-model gradient stops at the condition."""
    raw.setdefault("arch", {})["free_cond_grad"] = False
    return raw


PICK_TASKS = ("pick_place_bowl", "stack_cube")


def pick_shards(root: str | Path) -> list[int]:
    """The manifest indices of the shards holding any episode of a pick task (a DustBench recording's episode
    uid is `<task>_<index>_<hash>`; a shard at a task's edge holds some of the neighbouring task too)."""
    from dustdata.shards.manifest import read_episodes
    from phase_fit import episode_task   # bench/

    index = {s["path"]: i for i, s in enumerate(json.loads((Path(root) / "manifest.json").read_text())["shards"])}
    return sorted({index[e["shard"]] for e in read_episodes(root) if episode_task(e["uid"]) in PICK_TASKS})


def picks_up(raw: dict) -> dict:
    """The later-steps half of every batch split between the robot's whole data and its pick tasks' shards
    (a `subset` entry): robot 1.5, picks 1.5, starts 3 (unchanged)."""
    whole = next(e for e in raw["data"] if e["path"] == robot_path(raw) and "starts" not in e)
    whole["weight"] /= 2
    raw["data"].insert(1, {"path": whole["path"], "weight": whole["weight"], "subset": pick_shards(whole["path"])})
    return raw


def decisions(raw: dict) -> dict:
    """The starts entry (`starts = 4`) drawing the first 4 steps after every decision point instead (`decisions = 4`:
    each episode's start and each gripper change), at the same weight: half of every batch."""
    for e in raw["data"]:
        if "starts" in e:
            e["decisions"] = e.pop("starts")
    return raw


def human(raw: dict) -> dict:
    return with_free(raw, "human")


# each arm one change (or one named combination) on the shipped config, which trains the robot alone
ARMS = {
    "demo": ("the shipped config (pipelines/configs/demo_joint.toml): the robot alone", lambda raw: raw),
    "human": ("the simulated human hand as an action-free entry (robot 3, hand 1, starts 4)", human),
    "human_video": ("`human` and the arm's video as a further action-free entry of weight 1",
                    lambda raw: with_video(human(raw))),
    "human_b36": ("`human` with the hand's rows added to the batch: batch 36, 32 action rows on average",
                  lambda raw: action_rows_kept(human(raw))),
    "human_added": ("the hand's rows on top of the shipped batch: batch 36, robot 3, starts 3, the hand 0.75, so "
                    "the action rows are the shipped config's (16 later steps, 16 first steps on average) plus 4 of "
                    "the hand's", lambda raw: action_rows_kept(with_free(raw, "human", half=False))),
    "robot_free": ("`human` with the robot's own episodes in the hand's place (their actions masked): the same "
                   "share of action-free rows, with the robot's own frames", lambda raw: with_free(raw, "robot")),
    "human_detached": ("`human` with arch.free_cond_grad = false: the hand's world-model gradient stops at the "
                       "condition", lambda raw: detached(human(raw))),
    "events": ("the condition regression also on the first 4 steps after every change of the gripper command "
               "(`cond_aux_events`: after a grasp, where the cube goes is a second choice)",
               lambda raw: {**raw, "cond_aux_events": True}),
    "decisions": ("the starts entry draws the first 4 steps after every gripper change too (`decisions = 4` for "
                  "`starts = 4`, the same weight: after a grasp, where the cube goes is a second choice; the steps after "
                  "the 800 changes then make 40% of the entry's 8,000 samples, so the episode starts fall from half of "
                  "every batch to 30%)", decisions),
    "learned": ("the frames read by the keypoint conv encoder trained with the head (`frames = \"learned\"`: a "
                "4-layer conv stack, stride 4, 16 spatial-softmax keypoints per camera, as robomimic and Diffusion "
                "Policy read theirs) in place of the raw 6 x 6-pixel patches: where a cube lies in the wrist view is "
                "an image position, which the softmax gives directly", lambda raw: {**raw, "frames": "learned"}),
    "picks": ("the pick tasks' later steps drawn more: the half of every batch that is not episode starts split "
              "between the robot's whole data and the shards of its two pick tasks (`subset`), so their later steps "
              "are ~37% of a batch instead of ~24% and the other tasks' ~13% instead of ~26% (note 77: the picks "
              "underfit their own training data at 4500 steps)", picks_up),
    "lr6e-4": ("twice the learning rate (6e-4; the same warm-up and cosine; note 76 ran it on the 3000-step config, "
               "whose seeds' action losses were still falling at its end)", lambda raw: {**raw, "lr": 6e-4}),
    "steps4500": ("4500 steps (the cosine over them): 1.5x the config's before note 76, the shipped one's since",
                  lambda raw: {**raw, "steps": 4500}),
    "steps9000": ("9000 steps (the cosine over them): twice the shipped config's (note 77: at 4500 the picks underfit "
                  "their own training data, and fit it better than at 3000)", lambda raw: {**raw, "steps": 9000}),
    "steps13500": ("13500 steps (the cosine over them): three times the shipped config's, about the reproduction's "
                   "budget (30 min of the Intel kind, ~90 min of the AMD EPYC kind by the guide's ~3x)",
                   lambda raw: {**raw, "steps": 13500}),
    "steps13500_ema": ("`steps13500` keeping an EMA of the weights (`ema = 0.999`, with the trainer's warm-up), "
                       "evaluated with them (DIAGNOSIS.md section 6: the privileged head's EMA weights 63% against "
                       "its raw 48%, paired p = 0.049; never measured on the patches recipe)",
                       lambda raw: {**raw, "steps": 13500, "ema": 0.999}),
    "steps13500_shift0": ("`steps13500` without the random shift of the training frames (`frame_shift = 0`): at 13500 "
                          "steps the picks' releases scatter 2-3 cm around the goal in x and y (three seeds' funnels), "
                          "as far as the default 4-pixel shift moves a cube on the side camera (~2.8 cm); `shift0` "
                          "was measured only at 4500 steps, where the picks were 0 with and without it",
                          lambda raw: {**raw, "steps": 13500, "frame_shift": 0}),
    "steps13500_pool12": ("`steps13500` with each cell read at 12 x 12 pixels instead of 6 x 6 (`patch_pool = 12`: the "
                          "frame at 48 x 48, the same 16 tokens per camera): at 13500 steps the picks head for the named "
                          "cube but close 2.5-5 cm from it in x and y (note 86's funnels), where the side camera's "
                          "24 x 24 frame shows a cube ~1.5 pixels wide; `pool12` was measured only at 4500 steps, "
                          "where the picks failed at the choice", lambda raw: {**raw, "steps": 13500, "patch_pool": 12}),
    "steps13500_pool24": ("`steps13500` with each cell read at its full 24 x 24 pixels (`patch_pool = 24`: the 96 x 96 "
                          "frame unpooled, the same 16 tokens per camera): the side camera sees ~0.68 m over its 96 "
                          "rows, ~2.8 cm a pixel at 24 x 24 and ~0.7 cm at 96, where a stack's tolerance is 2 cm and "
                          "the picks close 2.5-5 cm from the cube (note 86's funnels)",
                          lambda raw: {**raw, "steps": 13500, "patch_pool": 24}),
    "steps13500_grid8": ("`steps13500` with an 8 x 8 grid of cells per camera, each still read at 6 x 6 pixels "
                         "(`patch_grid = 8`: the frame at 48 x 48 as with `pool12`, 64 tokens per camera instead of "
                         "16, each token's Linear as small as the shipped one's): note 88's `pool12` let the stack's "
                         "cubes go 2.0 cm from the goal against 5.1 cm, but its four-times-wider Linear carried "
                         "pick_place_bowl's choice worse to held-out layouts", lambda raw: {**raw, "steps": 13500,
                                                                                              "patch_grid": 8}),
    "steps13500_meanstd": ("`steps13500` with the action offsets normalized to unit std (`action_norm = \"mean_std\"`) "
                           "instead of the schema's min_max: the relative chunks' x offsets span -21..+23 cm, so min_max "
                           "makes a 1 cm miss 0.045 of the range and the gripper's flip 2, and the picks' open-loop "
                           "error is mostly the gripper while they close 2.5-5 cm off the cube (note 86)",
                           lambda raw: {**raw, "steps": 13500, "action_norm": "mean_std"}),
    "steps18000": ("18000 steps (the cosine over them): four times the shipped config's (note 81: at 9000 the picks "
                   "reach their second decision, and the transport chunks still miss the demos' own by ~3 cm)",
                   lambda raw: {**raw, "steps": 18000}),
    "steps3000": ("3000 steps (the cosine over them): the shipped config before note 76, and the base of every arm "
                  "run before it (notes 74-76)", lambda raw: {**raw, "steps": 3000}),
    "shift0": ("no random shift of the training frames (`frame_shift = 0`, the config's default 4): on the side camera "
               "a pixel is ~0.7 cm at the table, so a 4-pixel shift moves where a cube appears by up to ~2.8 cm, more "
               "than the ~1 cm the picks need (DIAGNOSIS.md section 8)", lambda raw: {**raw, "frame_shift": 0}),
    "pool12": ("each cell read at 12 x 12 pixels instead of 6 x 6 (`patch_pool = 12`: the frame at 48 x 48, the same "
               "16 tokens per camera): a cube on the side camera is ~1.5 pixels wide at 24 x 24",
               lambda raw: {**raw, "patch_pool": 12}),
    "shift0_pool12": ("`shift0` and `pool12` together: finer cells without the shift that moves a cube by more than "
                      "a cell's pixel", lambda raw: {**raw, "frame_shift": 0, "patch_pool": 12}),
    "human_video_b40": ("`human_video` with each action-free entry's rows added to the batch (40: 32 action rows, "
                        "4 of the hand's, 4 of the video's)", lambda raw: action_rows_kept(with_video(human(raw)))),
}


def arm_config(arm: str, data: Path, out: Path, seed: int) -> dict:
    """The raw config dict of one arm: the demo's, pointed at `data`, with the arm's change."""
    raw = tomllib.loads(CONFIG.read_text())
    for e in raw["data"]:
        e["path"] = str(data / Path(e["path"]).name)
    raw = ARMS[arm][1](copy.deepcopy(raw))
    raw.update(out=str(out), seed=seed)
    return raw


def toml_dump(raw: dict) -> str:
    """A TOML file of a config dict (scalars, lists of scalars, one [arch] table, [[data]] entries)."""
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)
    lines = [f"{k} = {value(v)}" for k, v in raw.items() if k not in ("arch", "data")]
    if raw.get("arch"):
        lines += ["", "[arch]", *[f"{k} = {value(v)}" for k, v in raw["arch"].items()]]
    for e in raw.get("data", []):
        lines += ["", "[[data]]", *[f"{k} = {value(v)}" for k, v in e.items()]]
    return "\n".join(lines) + "\n"


def successes(results: dict) -> dict[str, tuple[int, int]]:
    tasks = results["settings"][0]["tasks"]
    return {t: (v["successes"], v["episodes"]) for t, v in tasks.items()}


def evaluations(run: Path) -> list[tuple[Path, str]]:
    """Where each evaluation of a run goes, and with which weights (`dustdata eval --weights`): RUN.eval with the
    default (its EMA when it keeps one), and for a run whose config keeps an EMA, RUN.eval_raw with its raw weights."""
    ema = tomllib.loads((run.parent / f"{run.name}.toml").read_text()).get("ema", 0) > 0
    return [(run.parent / f"{run.name}.eval", "auto"), *([(run.parent / f"{run.name}.eval_raw", "raw")] if ema else [])]


def paired(a: dict, b: dict) -> dict:
    """Two evaluations of the same episodes (results.json, matched by task and episode seed): the episodes that
    succeed only in a, only in b, and the two-sided sign test's p over those that differ."""
    def won(results: dict) -> dict:
        return {(e["task"], e["seed"]): bool(e["success"]) for e in results["settings"][0].get("episodes", [])}
    wa, wb = won(a), won(b)
    both = wa.keys() & wb.keys()
    only_a, only_b = sum(wa[k] and not wb[k] for k in both), sum(wb[k] and not wa[k] for k in both)
    n = only_a + only_b
    p = min(1.0, 2 * sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2 ** n) if n else 1.0
    return {"episodes": len(both), "only_a": only_a, "only_b": only_b, "sign_test_p": round(p, 4)}


def summarize(out: Path, arms: list[str], seeds: list[int]) -> dict:
    from pipelines.evaluate import wilson
    from reproduce import final_action_loss   # bench/: the same training-loss summary as the reproduction's
    res: dict = {"bench": "demo_arms", "arms": {}}
    for arm in arms:
        per_seed, total = {}, [0, 0]
        for seed in seeds:
            run = out / f"{arm}_s{seed}"
            path = out / f"{arm}_s{seed}.eval" / "results.json"
            if not path.exists():
                continue
            results = json.loads(path.read_text())
            tasks = successes(results)
            s, n = sum(v[0] for v in tasks.values()), sum(v[1] for v in tasks.values())
            total = [total[0] + s, total[1] + n]
            timing = json.loads((run / "timing.json").read_text()) if (run / "timing.json").exists() else {}
            loss = final_action_loss(run)
            steps = sorted(json.loads(x)["step_time"] for x in (run / "metrics.jsonl").read_text().splitlines()
                           if x.strip() and "step_time" in x)
            per_seed[seed] = {"successes": s, "episodes": n, "tasks": {t: v[0] for t, v in tasks.items()},
                              "train_s": timing.get("train_s"), "median_step_s": round(steps[len(steps) // 2], 3)
                              if steps else None, "action_loss_last20": None if loss is None else round(loss, 4)}
            raw = out / f"{arm}_s{seed}.eval_raw" / "results.json"   # a run with an EMA: its raw weights too
            if raw.exists():
                raw_res = json.loads(raw.read_text())
                raw_tasks = successes(raw_res)
                per_seed[seed]["raw"] = {"successes": sum(v[0] for v in raw_tasks.values()),
                                         "tasks": {t: v[0] for t, v in raw_tasks.items()},
                                         "ema_vs_raw": paired(results, raw_res)}
        if per_seed:
            lo, hi = wilson(*total)
            res["arms"][arm] = {"change": ARMS[arm][0] if arm in ARMS else arm, "seeds": per_seed,
                                "pooled": {"successes": total[0], "episodes": total[1],
                                           "rate": round(total[0] / total[1], 4), "ci95": [round(lo, 4), round(hi, 4)]}}
    return res


def markdown(res: dict, cpu: str) -> str:
    lines = ["# The demo's config and its one-change variants (bench/demo_arms.py)", "",
             f"CPU: {cpu}. Each row one seed: the successes of 10 episodes per task; the arm's pooled success "
             "over its seeds with a 95% Wilson interval.", "",
             "`train s` is the wall of the training command (of its last invocation, if it was resumed); `step s` the "
             "median logged step.", "",
             "| arm | seed | successes | per task | train s | step s | action loss (last 20%) |",
             "|---|---|---|---|---|---|---|"]
    for arm, a in res["arms"].items():
        for seed, s in a["seeds"].items():
            tasks = ", ".join(f"{t} {v}" for t, v in s["tasks"].items())
            lines.append(f"| {arm} | {seed} | {s['successes']}/{s['episodes']} | {tasks} | {s['train_s']} | "
                         f"{s['median_step_s']} | {s['action_loss_last20']} |")
    raws = [(arm, seed, s) for arm, a in res["arms"].items() for seed, s in a["seeds"].items() if "raw" in s]
    if raws:
        lines += ["", "Runs that kept an EMA of the weights are evaluated with it (the rows above) and with their raw "
                  "weights, on the same episodes; the sign test counts the episodes that succeed with one only.", "",
                  "| arm | seed | EMA | raw | raw per task | only EMA | only raw | sign test p |",
                  "|---|---|---|---|---|---|---|---|"]
        for arm, seed, s in raws:
            r, pr = s["raw"], s["raw"]["ema_vs_raw"]
            tasks = ", ".join(f"{t} {v}" for t, v in r["tasks"].items())
            lines.append(f"| {arm} | {seed} | {s['successes']}/{s['episodes']} | {r['successes']}/{s['episodes']} | "
                         f"{tasks} | {pr['only_a']} | {pr['only_b']} | {pr['sign_test_p']} |")
    lines += ["", "| arm | change | pooled success | 95% CI |", "|---|---|---|---|"]
    for arm, a in res["arms"].items():
        p = a["pooled"]
        lines.append(f"| {arm} | {a['change']} | {p['successes']}/{p['episodes']} = {100 * p['rate']:.1f}% | "
                     f"[{100 * p['ci95'][0]:.1f}, {100 * p['ci95'][1]:.1f}] |")
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path("out/demo/data"), help="the demo's recorded data (robot, human, video)")
    p.add_argument("--out", type=Path, default=Path("out/demo_arms"))
    p.add_argument("--arms", default="demo,human", help=f"comma-separated, of: {', '.join(ARMS)}")
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--tasks", default="pick_place_bowl,stack_cube,open_drawer,close_drawer,push_zone,press_button")
    p.add_argument("--episodes", type=int, default=10, help="per task")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="passed to every `dustdata train`")
    p.add_argument("--report-only", action="store_true", help="summarize what is there; train nothing")
    args = p.parse_args()
    arms, seeds = args.arms.split(","), [int(s) for s in args.seeds.split(",")]
    unknown = [a for a in arms if a not in ARMS]
    if unknown:
        p.error(f"unknown arm(s) {', '.join(unknown)}; known: {', '.join(ARMS)}")
    sys.path.insert(0, str(REPO))
    from dustdata.cli import main as dustdata
    from pipelines.machine import cpu_model

    args.out.mkdir(parents=True, exist_ok=True)
    for arm in ([] if args.report_only else arms):
        for seed in seeds:
            run = args.out / f"{arm}_s{seed}"
            if not (run / "summary.json").exists():
                run.mkdir(parents=True, exist_ok=True)
                cfg = run.parent / f"{run.name}.toml"
                cfg.write_text(toml_dump(arm_config(arm, args.data.resolve(), run, seed)))
                t = time.time()
                print(f"== {arm} seed {seed}: dustdata train {cfg}", file=sys.stderr, flush=True)
                if dustdata(["train", str(cfg), "--resume", *[a for x in args.set for a in ("--set", x)]]):
                    raise SystemExit(f"demo_arms: training {run} failed")
                (run / "timing.json").write_text(json.dumps({"train_s": round(time.time() - t), "cpu": cpu_model()}))
            for ev, weights in evaluations(run):
                if not (ev / "results.json").exists():
                    print(f"== {arm} seed {seed}: dustdata eval --weights {weights}", file=sys.stderr, flush=True)
                    if dustdata(["eval", str(run), "--bench", "dustbench", "--embodiment", "dustbench_cartesian",
                                 "--tasks", args.tasks, "--episodes", str(args.episodes), "--workers", "2",
                                 "--out", str(ev), "--video", "0", "--weights", weights]):
                        raise SystemExit(f"demo_arms: evaluating {run} ({weights} weights) failed")
    res = summarize(args.out, arms, seeds)
    res["cpu"] = cpu_model()
    (args.out / "summary.json").write_text(json.dumps(res, indent=1))
    (args.out / "summary.md").write_text(markdown(res, res["cpu"]))
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
