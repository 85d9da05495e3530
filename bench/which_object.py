"""Does a failing policy go to the wrong object, or to none? (bench/DIAGNOSIS.md, note 24)

Runs a policy on the evaluator's own episodes (the same seeds as `dustdata eval`) and records, per episode,
which of the scene's candidate objects the gripper came closest to (the tool centre point's xy against each
object's xy, a drawer's at its handle; in a pick, only before the fingers first close), how close, and whether
the episode succeeded. An episode is `target` when its closest candidate is the named one and within --reach cm,
`other` when a wrong candidate is, `none` when the gripper reached none (the expert pushes a block from up to
~5 cm away: `none` there is loose). On a task whose objects differ only in colour (the drawers, the buttons), a
policy that finds the objects but not the named one splits target/other about evenly; one that finds no object
sits in `none`. Prints one JSON object and writes it to --out.

    python bench/which_object.py out/diag/runs/dust-vision-budget_demos100-s0 --weights ema --episodes 10

bench/diagnose.py's stage `which` runs it on the budget runs and writes the table of DIAGNOSIS.md section 9.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# the candidates (objects the instruction picks among) of each task, by kind; drawers are reached at the handle
CANDIDATES = {"pick_place_bowl": "cube", "stack_cube": "cube", "open_drawer": "drawer", "close_drawer": "drawer",
              "push_zone": "block", "press_button": "button"}
PICKS = ("pick_place_bowl", "stack_cube")   # tasks that grasp their named object: reaching counts until the grasp


def candidates(env) -> tuple[np.ndarray, int]:
    """xy [n, 2] of the task's candidate objects now (a drawer's: its sliding front, where the handle is), and
    the index of the named one."""
    from dustdata.sim.dustbench.privileged import _objects

    kind = CANDIDATES[env.task]
    objs = [(role, xyz) for k, role, xyz, _, _ in _objects(env) if k == kind]
    xy = np.array([xyz[:2] for _, xyz in objs], np.float64)
    if kind == "drawer":
        from dustdata.sim.dustbench.scene import DRAWER_BAR

        xy = np.array([env.data.xpos[env.model.body(f"drawer{i}:slide").id][:2] for i in range(len(objs))])
        xy[:, 0] += DRAWER_BAR[0]
    return xy, [role for role, _ in objs].index("target")


def episode(rollouts, task: str, seed: int, setting, expert_steps: int = 0) -> dict:
    env, obs = rollouts.start(task, seed, render=True)
    xy0, target = candidates(env)
    best = np.full(len(xy0), np.inf)
    done, info, steps, grasped = False, {"success": False}, 0, False
    picks = task in PICKS
    expert = None
    if expert_steps:   # the scripted expert drives the first steps (it has chosen the named object), then the policy
        from pipelines.evaluate import ExpertPolicy

        expert = ExpertPolicy()
        expert.reset(seed)
        expert.bind(env)
    while not done:
        if steps < expert_steps:   # the expert is closed-loop: one action, re-queried every step
            actions = expert.act(None, obs["state"], obs["instruction"], embodiment=rollouts.embodiment)[:1]
        else:
            actions = rollouts.act(obs, setting, env)[:rollouts.h]
        for i, action in enumerate(actions):
            steps += 1   # frames are rendered where the policy looks next
            obs, done, info = env.step(action, render=i == len(actions) - 1 and steps >= expert_steps)
            if not grasped:   # a pick's approach: until the fingers first close (a stack then goes to its goal cube)
                tcp = env.robot.tcp(env.data)
                best = np.minimum(best, np.linalg.norm(candidates(env)[0] - tcp[:2], axis=1))
                grasped = picks and env.robot.closure(env.data) > 0.5
            if done:
                break
    return {"seed": seed, "success": bool(info["success"]), "target": target, "closest": int(np.argmin(best)),
            "closest_cm": round(float(best.min()) * 100, 2), "dist_cm": (best * 100).round(2).tolist(), "steps": steps}


def which(policy_spec, weights: str = "auto", tasks=tuple(CANDIDATES), episodes: int = 10, seed_set: int = 0,
          reach_cm: float = 4.0, expert_steps: int = 0, log=None) -> dict:
    """Every task's episodes (the evaluator's seeds, its default exec horizon k // 2, N_A = 4, q = 1) ->
    {"tasks": {task: {"target", "other", "none", "successes", "episodes": [per-episode records]}}, ...}; with
    expert_steps the scripted expert acts the first steps of every episode (a hand-over: the expert has set off
    toward the named object, the policy goes on from there)."""
    from pipelines.evaluate import Rollouts, Setting, episode_seed, load_policy, resolve

    spec, info = resolve(str(policy_spec))
    policy = load_policy(spec, weights=weights)
    expert = spec == "expert"
    rollouts = Rollouts(policy, "dustbench_cartesian", 96, 4, 1 if expert else max(1, policy.chunk // 2))
    setting = Setting("joint", 1)
    report = {"policy": str(policy_spec), "checkpoint": info.get("checkpoint"), "weights": weights,
              "reach_cm": reach_cm, "expert_steps": expert_steps, "tasks": {}}
    for task in tasks:
        rows = [episode(rollouts, task, episode_seed(seed_set, task, e), setting, expert_steps) for e in range(episodes)]
        count = {"target": 0, "other": 0, "none": 0}
        for r in rows:
            r["went"] = "none" if r["closest_cm"] > reach_cm else "target" if r["closest"] == r["target"] else "other"
            count[r["went"]] += 1
        report["tasks"][task] = {**count, "successes": sum(r["success"] for r in rows), "episodes": rows}
        if log:
            log(f"{task} {count} successes {report['tasks'][task]['successes']}")
    return report


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policy", help="a training run (or `expert`)")
    p.add_argument("--weights", default="auto", choices=("auto", "ema", "raw"))
    p.add_argument("--tasks", default=",".join(CANDIDATES))
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed-set", type=int, default=0)
    p.add_argument("--reach", type=float, default=4.0, help="cm: how near the gripper must come to count as reaching")
    p.add_argument("--expert-steps", type=int, default=0, help="the scripted expert acts the first N control steps "
                   "of every episode, then the policy (0: the policy throughout)")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    report = which(args.policy, args.weights, args.tasks.split(","), args.episodes, args.seed_set, args.reach,
                   args.expert_steps, log=lambda line: print(line, file=sys.stderr, flush=True))
    summary = {t: {k: v for k, v in r.items() if k != "episodes"} for t, r in report["tasks"].items()}
    print(json.dumps(summary))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
