"""Are a recorded demo's frames the frames of its own step? (bench/DIAGNOSIS.md, note 46)

Replays each held-out demo's recorded actions in the evaluator's environment (same task and seed, frames
rendered as the evaluator renders them) and compares the frame recorded at control step t with the live frame
at t - 1, t and t + 1: mean absolute difference of the uint8 RGB values, per camera, over the episode's steps.
A converter or recorder that paired each state with a later (or earlier) frame would show its smallest
difference off 0, and a policy trained on it would read where the arm is going from its frames, which no frame
at evaluation shows. The live state is compared with the recorded one too (the harness's check). Prints one
JSON object; with --out writes it.

    python bench/frame_sync.py out/diag/data/robot_heldout --out bench/diagnosis/diagnose/frame_sync.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

OFFSETS = (-1, 0, 1)


def episodes(dataset: Path) -> dict[str, dict]:
    """uid -> {task, seed, side [T] uint8 frames, wrist, actions [T, d_a] (each step's executed action), states}."""
    from dustdata.samples import decode_jpeg, decode_npy
    from dustdata.shards.manifest import load_manifest, read_episodes
    from dustdata.shards.rewrite import read_samples
    from dustdata.sim.dustbench.privileged import episode_source

    source = {r["uid"]: r["source"] for r in read_episodes(dataset)}
    want = ("meta.json", "action.npy", "side.jpg", "wrist.jpg", "state.npy")
    eps: dict[str, dict] = {}
    for shard in load_manifest(dataset)["shards"]:
        for _, m in read_samples(dataset / shard["path"], lambda k, s: s in want):
            uid = json.loads(m["meta.json"])["episode"]
            e = eps.setdefault(uid, {"side": [], "wrist": [], "actions": [], "states": []})
            e["side"].append(decode_jpeg(m["side.jpg"]))
            e["wrist"].append(decode_jpeg(m["wrist.jpg"]))
            e["actions"].append(decode_npy(m["action.npy"])[0])   # a_t: the chunk's first row
            e["states"].append(decode_npy(m["state.npy"]))
    for uid, e in eps.items():
        e["task"], e["seed"] = episode_source(source[uid])
    return eps


def check(dataset: Path, embodiment: str = "dustbench_cartesian", size: int = 96) -> dict:
    from dustdata.sim.dustbench.env import make_env

    rows = []
    for uid, e in episodes(dataset).items():
        env = make_env(e["task"], embodiment, e["seed"], size)
        obs = env.reset(seed=e["seed"], render=True)
        live, gap = [], 0.0
        for t, action in enumerate(e["actions"]):
            live.append(obs["images"])
            gap = max(gap, float(np.abs(obs["state"] - e["states"][t]).max()))
            obs, _, _ = env.step(action, render=True)
        env.close()
        n = len(live)
        mad = {cam: {str(o): round(float(np.mean([np.abs(e[cam][t].astype(np.float32) - live[t + o][cam]).mean()
                                                   for t in range(1, n - 1)])), 3) for o in OFFSETS}
               for cam in ("side", "wrist")}
        rows.append({"episode": uid, "steps": n, "mad": mad, "state_gap": gap})
    best = {cam: {str(o): sum(min(OFFSETS, key=lambda q: r["mad"][cam][str(q)]) == o for r in rows) for o in OFFSETS}
            for cam in ("side", "wrist")}
    mean = {cam: {str(o): round(float(np.mean([r["mad"][cam][str(o)] for r in rows])), 2) for o in OFFSETS}
            for cam in ("side", "wrist")}
    return {"dataset": str(dataset), "episodes": len(rows), "mean_mad": mean, "best_offset_count": best,
            "largest_state_gap": max(r["state_gap"] for r in rows), "per_episode": rows}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path, help="a converted DustBench dataset (its frames and actions)")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    got = check(args.dataset)
    print(json.dumps({k: v for k, v in got.items() if k != "per_episode"}))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(got, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
