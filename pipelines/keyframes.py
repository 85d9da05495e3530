"""Keyframe weights: weight each sample's action loss by how little its state alone says about its action.

    weights, report = keyframe_weights(["data/robot"], power=1.0)   # {sample key: weight}, a summary

A behaviour-cloning policy that sees its own state can fit most samples without its frames or its
instruction: halfway to the red cube, "keep going the way the arm is going" predicts the chunk. Only
the few samples where the choice is made (the first steps, before the arm has set off) need the
instruction, and they are a few percent of the loss, so a policy learns to continue well and to choose
at random: the copycat problem (Wen et al. 2020, "Fighting Copycat Agents in Behavioral Cloning from
Observation Histories"; their keyframe weighting, Wen et al. 2021, weights samples by a history-only
model's error). Here the state-only model is nonparametric: each sample's action chunk against the mean
chunk of its `k` nearest samples in state space from *other* episodes (states and chunks z-scored per
dimension, datasets of one embodiment's shapes pooled). Its squared error, over the mean error, to the
`power`, normalized to mean 1, is the sample's weight: 0 is uniform; 1 weights a sample in proportion
to what its state leaves unexplained. Samples of datasets without actions keep weight 1.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def _read(root: Path) -> list[tuple[str, str, int, np.ndarray, np.ndarray]]:
    """(key, episode, t, state, flattened action chunk) of every sample of a dataset with actions."""
    from dustdata.samples import decode_npy
    from dustdata.shards.manifest import load_manifest
    from dustdata.shards.rewrite import read_samples

    want = ("meta.json", "state.npy", "action.npy")
    rows = []
    for shard in load_manifest(root)["shards"]:
        for key, m in read_samples(root / shard["path"], lambda _k, suffix: suffix in want):
            if "action.npy" not in m or "state.npy" not in m:
                continue
            meta = json.loads(m["meta.json"])
            rows.append((key, str(meta["episode"]), int(meta["t"]), decode_npy(m["state.npy"]).astype(np.float32),
                         decode_npy(m["action.npy"]).astype(np.float32).ravel()))
    return rows


def _errors(states: np.ndarray, actions: np.ndarray, episodes: np.ndarray, k: int, block: int = 2048) -> np.ndarray:
    import torch

    def z(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy((x - x.mean(0)) / (x.std(0) + 1e-6))

    counts = np.bincount(np.unique(episodes, return_inverse=True)[1])
    if len(counts) < 2:
        raise ValueError("keyframe weights need samples of at least two episodes")
    s, a, ep = z(states), z(actions), torch.from_numpy(episodes)
    k = max(1, min(k, len(s) - int(counts.max())))   # every sample has k neighbours in other episodes
    err = np.zeros(len(s), np.float64)
    for i in range(0, len(s), block):
        d = torch.cdist(s[i:i + block], s)
        d[ep[i:i + block, None] == ep[None]] = float("inf")   # neighbours from other episodes only
        near = d.topk(k, largest=False).indices
        err[i:i + block] = ((a[i:i + block] - a[near].mean(1)) ** 2).mean(1).numpy()
    return err


def keyframe_weights(paths, power: float = 1.0, k: int = 16) -> tuple[dict[str, float], dict]:
    """{sample key: weight} over every dataset in `paths`, and a summary (mean weight by step t, quantiles)."""
    if power < 0:
        raise ValueError(f"keyframe_weight must be >= 0, got {power}")
    groups: dict[tuple, list] = {}
    for root in paths:
        for row in _read(Path(root)):
            groups.setdefault((len(row[3]), len(row[4])), []).append(row)
    weights: dict[str, float] = {}
    by_t: dict[int, list[float]] = {}
    for rows in groups.values():
        if len({r[1] for r in rows}) < 2:
            w = np.ones(len(rows))
        else:
            ep = np.unique([r[1] for r in rows], return_inverse=True)[1]
            err = _errors(np.stack([r[3] for r in rows]), np.stack([r[4] for r in rows]), ep, k)
            w = (err / max(err.mean(), 1e-12)) ** power
            w = w / w.mean()
        for (key, _, t, _, _), wi in zip(rows, w):
            if key in weights:
                raise ValueError(f"keyframe_weight: sample key {key!r} occurs in two datasets of the mixture")
            weights[key] = float(wi)
            by_t.setdefault(t, []).append(float(wi))
    values = np.array(list(weights.values())) if weights else np.ones(1)
    summary = {"power": power, "k": k, "samples": len(weights),
               "quantiles": dict(zip(("10", "50", "90", "99"), np.quantile(values, [0.1, 0.5, 0.9, 0.99]).round(3).tolist())),
               "mean_by_t": {str(t): round(float(np.mean(v)), 3) for t, v in sorted(by_t.items())[:20]}}
    return weights, summary


def start_weights(paths, steps: int, weight: float) -> tuple[dict[str, float], dict]:
    """{sample key: weight}: `weight` for a sample among its episode's first `steps` control steps, 1 after,
    normalized to mean 1 over every sample with actions; and a summary as keyframe_weights gives. Where every
    episode starts from about one pose, its first steps are where the choice is made (which object the
    instruction names), before the arm's own motion says which way it goes: a few percent of the samples,
    weighted up so the loss hears them."""
    if weight <= 0 or steps < 1:
        raise ValueError(f"start_weight must be > 0 and start_steps >= 1, got {weight} and {steps}")
    rows = [(key, t) for root in paths for key, _, t, _, _ in _read(Path(root))]
    if not rows:
        raise ValueError("start_weight: the mixture has no samples with actions")
    raw = np.array([weight if t < steps else 1.0 for _, t in rows])
    w = raw / raw.mean()
    weights: dict[str, float] = {}
    by_t: dict[int, list[float]] = {}
    for (key, t), wi in zip(rows, w):
        if key in weights:
            raise ValueError(f"start_weight: sample key {key!r} occurs in two datasets of the mixture")
        weights[key] = float(wi)
        by_t.setdefault(t, []).append(float(wi))
    first = float(w[[t < steps for _, t in rows]].sum() / w.sum())
    summary = {"start_weight": weight, "start_steps": steps, "samples": len(weights),
               "share_of_first_steps": round(first, 4),
               "mean_by_t": {str(t): round(float(np.mean(v)), 3) for t, v in sorted(by_t.items())[:20]}}
    return weights, summary


def binary_commands(embodiments: dict) -> dict[str, list[int]]:
    """{embodiment name: indices of its binary action commands} (action fields with norm "binary": a gripper's
    open/close) from a manifest's `embodiments`."""
    from dustdata.embodiment import Embodiment

    return {name: [i for i, m in enumerate(Embodiment(spec).norm_modes("action")) if m == "binary"]
            for name, spec in embodiments.items()}


def shard_decision_steps(path, binary: dict[str, list[int]]) -> tuple[dict[str, int], int, int]:
    """({sample key: control steps since its episode's last decision point}, decision points after the starts,
    episodes) over one shard's samples with actions (see decision_steps; every episode whole in the shard)."""
    from dustdata.samples import decode_npy
    from dustdata.shards.rewrite import read_samples

    episodes: dict[str, list[tuple[int, str, np.ndarray]]] = {}
    want = ("meta.json", "action.npy")
    for key, m in read_samples(Path(path), lambda _k, suffix: suffix in want):
        if "action.npy" not in m:
            continue
        meta = json.loads(m["meta.json"])
        command = decode_npy(m["action.npy"])[0, binary.get(meta["embodiment"], [])] > 0.5
        episodes.setdefault(str(meta["episode"]), []).append((int(meta["t"]), key, command))
    since: dict[str, int] = {}
    events = 0
    for rows in episodes.values():
        rows.sort(key=lambda r: r[0])
        last, before = rows[0][0], None
        for t, key, command in rows:
            if before is not None and not np.array_equal(command, before):
                last, events = t, events + 1
            since[key], before = t - last, command
    return since, events, len(episodes)


def decision_steps(paths) -> tuple[dict[str, int], dict]:
    """{sample key: control steps since its episode's last decision point}, and a summary. The decision points are
    the episode's start and each step where a binary action command (a gripper closing or opening: an action field
    with norm "binary" in its embodiment's spec) differs from the step before: where the next choice is made (after
    a grasp, where to carry the object), as the start is where the first is. With arch.cond_aux_starts = n the
    condition regression then counts the n samples after every decision point, not only the first n of an episode.
    An embodiment without binary commands has its start only; samples without actions are left out."""
    from dustdata.shards.manifest import load_manifest

    since: dict[str, int] = {}
    events = episode_count = 0
    for root in map(Path, paths):
        manifest = load_manifest(root)
        binary = binary_commands(manifest["embodiments"])
        for shard in manifest["shards"]:
            got, n_events, n_episodes = shard_decision_steps(root / shard["path"], binary)
            events, episode_count = events + n_events, episode_count + n_episodes
            for key, value in got.items():
                if key in since:
                    raise ValueError(f"cond_aux_events: sample key {key!r} occurs in two datasets of the mixture")
                since[key] = value
    if not since:
        raise ValueError("cond_aux_events: the mixture has no samples with actions")
    summary = {"samples": len(since), "events": events, "episodes": episode_count}
    return since, summary
