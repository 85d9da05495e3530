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

`--first N` measures the choice alone, the part of an episode where only the frames and the instruction can
tell the policy where to go (every episode starts from the same home pose): the policy acts for its first N
control steps only, and the episode counts as heading to the candidate whose direction from the gripper's start
is nearest (largest cosine, in xy) to the way the gripper moved. Short, so many episodes per task are cheap:
an estimate of the choice with a narrower interval than a closed-loop success rate of the same cost.

    python bench/which_object.py expert --first 8 --episodes 30

For the picks it also reports how far each episode got (`funnel`): the fingers' first close (how far, in xy,
from the named cube, and the gripper's height then), the named cube held (lifted above 6 cm within 3 cm of the gripper, the expert's own test),
carried over its goal (held within 3 cm of the named bowl's or bottom cube's xy, and from which step), where it
was let go (the cube's xy from its goal and its height when the fingers first opened after holding it), and success.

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


def pick_roles(env) -> tuple[np.ndarray, np.ndarray]:
    """A pick's named cube (xyz) and its goal (xy: the named bowl, or the cube to stack on) now."""
    from dustdata.sim.dustbench.privileged import _objects

    objs = {role: xyz for _, role, xyz, _, _ in _objects(env) if role in ("target", "goal")}
    return objs["target"], objs["goal"][:2]


def funnel_step(env, f: dict, step: int) -> None:
    """Update a pick's funnel `f` after control step `step`: where the fingers first closed (xy cm from the named
    cube), whether the named cube was held (lifted above 6 cm within 3 cm of the TCP, the expert's own test),
    whether (and from which step) it was carried over its goal (held, within 3 cm of the goal's xy), and where
    the fingers first opened after it was held: the cube's xy cm from its goal and its height then (a stack
    needs 2 cm; the expert lets go 0.3 cm from it, a stack's cube at ~6 cm, a bowl's at ~2)."""
    from dustdata.sim.dustbench.experts import held

    cube, goal = pick_roles(env)
    tcp = env.robot.tcp(env.data)
    if f["first_close_cm"] is None and env.robot.closure(env.data) > 0.5:
        f["first_close_cm"] = round(float(np.linalg.norm(cube[:2] - tcp[:2])) * 100, 2)
        f["first_close_z_cm"] = round(float(tcp[2]) * 100, 2)   # the TCP's height (the expert grasps at ~2 cm)
    holding = held(env, f"cube{env.layout['target']}")
    if f["held"] and f["release_cm"] is None and env.robot.closure(env.data) < 0.5:
        f["release_cm"] = round(float(np.linalg.norm(cube[:2] - goal)) * 100, 2)
        f["release_z_cm"] = round(float(cube[2]) * 100, 2)
        f["release_dxy_cm"] = ((cube[:2] - goal) * 100).round(2).tolist()   # the cube's offset from its goal
        f["release_tcp_dxy_cm"] = ((tcp[:2] - goal) * 100).round(2).tolist()   # the gripper's
    f["held"] = f["held"] or holding
    if holding and f["over_goal_step"] is None and np.linalg.norm(cube[:2] - goal) < 0.03:
        f["over_goal_step"] = step
    f["over_goal"] = f["over_goal_step"] is not None


def funnel_summary(funnels: list[dict], reached: int, successes: int) -> dict:
    """A pick task's funnel over its episodes: counts, and the medians (upper) of each measure where it was taken."""
    def median(key):
        v = sorted(f[key] for f in funnels if f[key] is not None)
        return v[len(v) // 2] if v else None
    return {"reached": reached, "closed": sum(f["first_close_cm"] is not None for f in funnels),
            "first_close_cm_median": median("first_close_cm"), "first_close_z_cm_median": median("first_close_z_cm"),
            "held": sum(f["held"] for f in funnels), "over_goal": sum(f["over_goal"] for f in funnels),
            "released": sum(f["release_cm"] is not None for f in funnels), "release_cm_median": median("release_cm"),
            "release_z_cm_median": median("release_z_cm"), "over_goal_step_median": median("over_goal_step"),
            "successes": successes}


def episode(rollouts, task: str, seed: int, setting, expert_steps: int = 0) -> dict:
    env, obs = rollouts.start(task, seed, render=True)
    xy0, target = candidates(env)
    best = np.full(len(xy0), np.inf)
    done, info, steps, grasped = False, {"success": False}, 0, False
    picks = task in PICKS
    funnel = {"first_close_cm": None, "first_close_z_cm": None, "held": False, "over_goal": False,
              "over_goal_step": None, "release_cm": None, "release_z_cm": None, "release_dxy_cm": None,
              "release_tcp_dxy_cm": None}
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
            if picks:
                funnel_step(env, funnel, steps)
            if done:
                break
    return {"seed": seed, "success": bool(info["success"]), "target": target, "closest": int(np.argmin(best)),
            "closest_cm": round(float(best.min()) * 100, 2), "dist_cm": (best * 100).round(2).tolist(), "steps": steps,
            **({"funnel": funnel} if picks else {})}


def heading(rollouts, task: str, seed: int, setting, steps: int) -> dict:
    """The policy's first `steps` control steps of an episode (its plans executed as in an evaluation); which
    candidate the gripper's xy displacement points at (largest cosine with the direction to each candidate from
    where the gripper started), and how far it moved."""
    env, obs = rollouts.start(task, seed, render=True)
    xy0, target = candidates(env)
    start = env.robot.tcp(env.data)[:2].copy()
    done, taken = False, 0
    while taken < steps and not done:
        actions = rollouts.act(obs, setting, env)[:rollouts.h]
        for i, action in enumerate(actions[:steps - taken]):
            taken += 1
            obs, done, _ = env.step(action, render=i == len(actions) - 1)
            if done:
                break
    moved = env.robot.tcp(env.data)[:2] - start
    to = xy0 - start
    cos = to @ moved / (np.linalg.norm(to, axis=1) * np.linalg.norm(moved) + 1e-9)
    return {"seed": seed, "target": target, "heads": int(np.argmax(cos)), "cos": cos.round(3).tolist(),
            "moved_cm": round(float(np.linalg.norm(moved)) * 100, 2), "steps": taken}


def which(policy_spec, weights: str = "auto", tasks=tuple(CANDIDATES), episodes: int = 10, seed_set: int = 0,
          reach_cm: float = 4.0, expert_steps: int = 0, log=None, first: int = 0) -> dict:
    """Every task's episodes (the evaluator's seeds, its default exec horizon k // 2, N_A = 4, q = 1) ->
    {"tasks": {task: {"target", "other", "none", "successes", "episodes": [per-episode records]}}, ...}; with
    expert_steps the scripted expert acts the first steps of every episode (a hand-over: the expert has set off
    toward the named object, the policy goes on from there). With `first` N only the first N control steps:
    {"tasks": {task: {"named", "other", "episodes"}}, "named", "episodes"}: how often the gripper set off toward
    the named object (`heading`)."""
    from pipelines.evaluate import Rollouts, Setting, episode_seed, load_policy, resolve

    spec, info = resolve(str(policy_spec))
    policy = load_policy(spec, weights=weights)
    expert = spec == "expert"
    rollouts = Rollouts(policy, "dustbench_cartesian", 96, 4, 1 if expert else max(1, policy.chunk // 2))
    setting = Setting("joint", 1)
    report = {"policy": str(policy_spec), "checkpoint": info.get("checkpoint"), "weights": weights,
              "reach_cm": reach_cm, "expert_steps": expert_steps, "first": first, "tasks": {}}
    if first:
        for task in tasks:
            rows = [heading(rollouts, task, episode_seed(seed_set, task, e), setting, first) for e in range(episodes)]
            named = sum(r["heads"] == r["target"] for r in rows)
            report["tasks"][task] = {"named": named, "other": len(rows) - named,
                                     "chance": round(1 / len(rows[0]["cos"]), 3), "episodes": rows}
            if log:
                log(f"{task}: heads to the named object in {named} of {len(rows)}")
        report["named"] = sum(r["named"] for r in report["tasks"].values())
        report["episodes"] = episodes * len(tasks)
        return report
    for task in tasks:
        rows = [episode(rollouts, task, episode_seed(seed_set, task, e), setting, expert_steps) for e in range(episodes)]
        count = {"target": 0, "other": 0, "none": 0}
        for r in rows:
            r["went"] = "none" if r["closest_cm"] > reach_cm else "target" if r["closest"] == r["target"] else "other"
            count[r["went"]] += 1
        report["tasks"][task] = {**count, "successes": sum(r["success"] for r in rows), "episodes": rows}
        if task in PICKS:   # how far the picks get: reached the named cube, held it, carried it over its goal
            report["tasks"][task]["funnel"] = funnel_summary([r["funnel"] for r in rows], count["target"],
                                                             report["tasks"][task]["successes"])
        if log:
            log(f"{task} {count} successes {report['tasks'][task]['successes']}"
                + (f" funnel {report['tasks'][task]['funnel']}" if task in PICKS else ""))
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
    p.add_argument("--first", type=int, default=0, help="only the first N control steps of every episode: which "
                   "candidate the gripper sets off toward (0: whole episodes, which one it reaches)")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    report = which(args.policy, args.weights, args.tasks.split(","), args.episodes, args.seed_set, args.reach,
                   args.expert_steps, log=lambda line: print(line, file=sys.stderr, flush=True), first=args.first)
    summary = {t: {k: v for k, v in r.items() if k != "episodes"} for t, r in report["tasks"].items()}
    if args.first:
        summary["all"] = {"named": report["named"], "episodes": report["episodes"]}
    print(json.dumps(summary))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
