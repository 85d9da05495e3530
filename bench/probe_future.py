"""How much does the world-model target say about the action chunk? Ridge probes on a dataset.

  python bench/probe_future.py [DATA] [--batches 120] [--grid 4] [--cameras side,wrist]

DUST's action stream can only gain from the future-vision stream what the future embedding o_{t+k}
says about A_t beyond the current condition. This fits closed-form ridge regressions from
(state, current condition tokens) and from the same plus the true future embedding to the chunk,
on a split by episode, and prints the held-out MSEs and their ratio as JSON. A ratio near 1 means the
future target adds little that a linear read-out can use (an upper bound on neither side: the model
is not linear, but a small ratio here is what the paper's inverse-dynamics table relies on).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
LAMBDAS = (10.0, 100.0, 1000.0)


def ridge_mse(x: np.ndarray, y: np.ndarray, tr: np.ndarray, te: np.ndarray) -> tuple[float, float, int]:
    """The best held-out MSE over LAMBDAS of a standardized ridge fit (dual form when wide), its
    lambda, and the number of features that vary (padding dropped)."""
    x = x[:, x[tr].std(0) > 1e-6]
    x = (x - x[tr].mean(0)) / x[tr].std(0)
    x = np.hstack([x, np.ones((len(x), 1))])
    a, b = x[tr], y[tr]
    best = (float("inf"), 0.0)
    for lam in LAMBDAS:
        if a.shape[1] > a.shape[0]:
            pred = x[te] @ (a.T @ np.linalg.solve(a @ a.T + lam * np.eye(len(a)), b))
        else:
            pred = x[te] @ np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ b)
        best = min(best, (float(((pred - y[te]) ** 2).mean()), lam))
    return (*best, x.shape[1] - 1)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data", nargs="?", type=Path, default=REPO / "out" / "demo" / "data" / "robot",
                   help="an embedded dataset with stats (default %(default)s, written by `make demo`)")
    p.add_argument("--batches", type=int, default=120,
                   help="batches of 64 read (a sample read twice is kept once; the demo's robot set is ~68)")
    p.add_argument("--grid", type=int, default=4, help="vision grid of the condition and the future (the demo's 4)")
    p.add_argument("--cameras", default="side,wrist")
    p.add_argument("--test-fraction", type=float, default=0.2, help="of the episodes")
    args = p.parse_args()
    sys.path.insert(0, str(REPO))
    sys.path.insert(0, str(REPO / "bench"))
    import torch

    from pipelines.data import MixtureSpec, make_loader
    from report import cpu_model

    torch.set_num_threads(1)
    spec = MixtureSpec.from_config([{"path": str(args.data)}], vision_grid=args.grid, max_text_tokens=16,
                                   cameras=args.cameras.split(","))
    batches = [b for _, b in zip(range(args.batches), make_loader(spec, 64, num_workers=0, seed=7))]
    keys = [k for b in batches for k in b["keys"]]
    first = np.unique(keys, return_index=True)[1]
    cat = lambda k: torch.cat([b[k] for b in batches]).float().numpy()[first]
    state, action, mask, cond, future = (cat(k) for k in ("state", "action", "action_mask", "cond", "future"))
    n = len(state)
    episode = np.array([keys[i].rsplit("_", 1)[0] for i in first])   # key = episode_sampleindex
    names = np.unique(episode)
    rng = np.random.default_rng(0)
    test_eps = set(rng.choice(names, max(1, int(len(names) * args.test_fraction)), replace=False))
    te = np.flatnonzero([e in test_eps for e in episode])
    tr = np.flatnonzero([e not in test_eps for e in episode])
    y = action[:, :, mask.any((0, 1))].reshape(n, -1)
    feats = {"state": state, "state+cond": np.hstack([state, cond.reshape(n, -1)]),
             "state+cond+future": np.hstack([state, cond.reshape(n, -1), future.reshape(n, -1)])}
    out: dict = {"bench": "probe_future", "data": str(args.data), "cpu": cpu_model(), "samples": n,
                 "episodes": len(names), "train": len(tr), "test": len(te), "grid": args.grid,
                 "future_tokens": list(future.shape[1:]), "action_variance": float(y[te].var(0).mean())}
    for name, x in feats.items():
        mse, lam, used = ridge_mse(x, y, tr, te)
        out[name] = {"test_mse": round(mse, 4), "lambda": lam, "features": used}
    out["ratio_future_vs_cond"] = round(out["state+cond+future"]["test_mse"] / out["state+cond"]["test_mse"], 3)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
