"""`dustdata stats`: exact per-embodiment, per-dimension statistics of state and action.

Reads only the `.npy` members (never decodes an image). Quantiles are computed over all values
at once, so they stay exact for merged datasets instead of being averaged across parts. The
action statistics are over a_t, the first row of each chunk A_t, so each action counts once.
`action_relative` is over every real row of every chunk in the relative frame (a_{t+i} - s_t for the
action dims paired with a state dim, see Embodiment.relative_index; the others as they are): what a
run with `action_frame = "relative"` normalizes by.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dustdata.embodiment import Embodiment
from dustdata.samples import decode_npy, episode_of
from dustdata.shards.files import json_bytes, sha256_file, write_atomic
from dustdata.shards.manifest import STATS, DatasetError, load_manifest, read_episodes, write_manifest
from dustdata.shards.tarscan import scan

WANT = ("state.npy", "action.npy", "action_mask.npy")

QUANTILES = {"q01": 0.01, "q99": 0.99}


def summarize(values: np.ndarray, names: list[str]) -> dict:
    v = values.astype(np.float64)
    q = np.quantile(v, list(QUANTILES.values()), axis=0)
    return {"count": int(len(v)), "names": names,
            "mean": v.mean(0).tolist(), "std": v.std(0).tolist(),
            "min": v.min(0).tolist(), "max": v.max(0).tolist(),
            **{k: q[i].tolist() for i, k in enumerate(QUANTILES)}}


def compute(root: str | Path, on_shard=None) -> dict:
    """Statistics of the dataset at `root`: {"embodiments": {name: {"state": ..., "action": ...}}}."""
    root = Path(root)
    manifest = load_manifest(root)
    emb_of = {r["uid"]: r["embodiment"] for r in read_episodes(root) if r["status"] == "ok"}
    values: dict[str, dict[str, list]] = {n: {"state": [], "action": [], "relative": []}
                                          for n in manifest["embodiments"]}
    rel = {n: np.array(Embodiment(spec).relative_index(), int) for n, spec in manifest["embodiments"].items()}
    for shard in manifest["shards"]:
        path, n, sample = root / shard["path"], 0, {}
        for key, suffix, data in scan(path, lambda _, suffix: suffix in WANT):
            if episode_of(key) not in emb_of:
                raise DatasetError(f"{path}: key {key}: episode not in episodes.parquet")
            a, name = decode_npy(data), emb_of[episode_of(key)]
            if suffix == "state.npy":
                values[name]["state"].append(a)
                n += 1
            elif suffix == "action.npy":
                values[name]["action"].append(a[0])
            if sample.get("key") != key:
                sample = {"key": key}
            sample[suffix] = a
            if len(sample) == len(WANT) + 1:   # a sample's state, chunk and mask: its relative chunk
                chunk, idx = sample["action.npy"].astype(np.float64), rel[name]
                chunk[:, idx >= 0] -= sample["state.npy"].astype(np.float64)[idx[idx >= 0]]
                values[name]["relative"].append(chunk[sample["action_mask.npy"].astype(bool)])
        if n != shard["samples"]:
            # tarfile ends quietly at a cut-off header: never compute statistics over part of a shard.
            raise DatasetError(f"{path}: {n} samples, the manifest says {shard['samples']} (run dustdata validate)")
        if on_shard:
            on_shard()
    out = {"schema_version": manifest["schema_version"], "embodiments": {},
           "shards_sha256": [s["sha256"] for s in manifest["shards"]]}
    for name, spec in manifest["embodiments"].items():
        emb, entry = Embodiment(spec), {}
        for which in ("state", "action"):
            rows = values[name][which]
            if rows and emb.dim_names(which):
                entry[which] = summarize(np.stack(rows), emb.dim_names(which))
                entry[which]["norm"] = emb.norm_modes(which)
        rows = values[name]["relative"]
        if rows and emb.dim_names("action") and sum(len(r) for r in rows):
            entry["action_relative"] = summarize(np.concatenate(rows), emb.dim_names("action"))
            entry["action_relative"].update(norm=emb.norm_modes("action"), state_index=emb.relative_index())
        out["embodiments"][name] = entry
    return out


def write(root: str | Path, stats: dict, out: str | Path | None = None) -> Path:
    """Write stats to `root/stats.json` and record it in the manifest, or only to `out`."""
    root = Path(root)
    data = json_bytes(stats)
    if out is not None:
        write_atomic(Path(out), data)
        return Path(out)
    path = root / STATS
    write_atomic(path, data)
    manifest = load_manifest(root)
    manifest["stats"] = {"path": STATS, "sha256": sha256_file(path)}
    write_manifest(root, manifest)
    return path
