"""`dustdata validate`: check a dataset against its contract, listing every problem found.

Manifest and meta.json schemas, shard sizes and sha256, every member decodes, shapes and dtypes
match the embodiment, values are finite, keys are unique, timestamps increase and episodes are
contiguous within one shard, and the manifest's and episodes.parquet's counts match the shards.
"""
from __future__ import annotations

import json
import tarfile
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

import schemas
from dustdata.embodiment import Embodiment
from dustdata.samples import MemberError, decode_jpeg, decode_npy
from dustdata.shards.files import sha256_file
from dustdata.shards.manifest import DatasetError, load_manifest, read_episodes


def _split(name: str) -> tuple[str, str]:
    base = name.rsplit("/", 1)[-1]
    key, _, suffix = base.partition(".")
    return key, suffix


class _ShardCheck:
    """Checks one shard's samples; collects problems and what it saw of each episode."""

    def __init__(self, manifest: dict, shard: dict, root: Path):
        self.m, self.shard, self.root = manifest, shard, root
        self.embs = {n: Embodiment(s) for n, s in manifest["embodiments"].items()}
        self.problems: list[str] = []
        self.episodes: dict[str, dict] = {}  # uid -> {"frames", "length"}
        self.samples = 0
        self.keys_done: set[str] = set()
        self._last_uid: str | None = None

    def problem(self, where: str, what: str) -> None:
        self.problems.append(f"{self.shard['path']}: {where}: {what}")

    def run(self) -> "_ShardCheck":
        path = self.root / self.shard["path"]
        if not path.is_file():
            self.problem("file", "missing")
            return self
        size = path.stat().st_size
        if size != self.shard["bytes"]:
            self.problem("file", f"{size} bytes, manifest says {self.shard['bytes']} (truncated or altered)")
        elif sha256_file(path) != self.shard["sha256"]:
            self.problem("file", "sha256 differs from the manifest's (the shard was altered or corrupted)")
        key, members = None, {}
        try:
            with tarfile.open(path, "r:") as tar:
                for info in tar:
                    if not info.isreg():
                        self.problem(info.name, "not a regular file")
                        continue
                    k, suffix = _split(info.name)
                    if k != key:
                        if key is not None:
                            self.sample(key, members)
                        key, members = k, {}
                    if suffix in members:
                        self.problem(f"key {k}", f"member {suffix} appears twice")
                    members[suffix] = tar.extractfile(info).read()
        except (tarfile.TarError, OSError, EOFError) as exc:
            self.problem(f"after key {key}" if key else "start", f"unreadable tar ({exc})")
            return self
        if key is not None:
            self.sample(key, members)
        if self.samples != self.shard["samples"]:
            self.problem("counts", f"{self.samples} samples, manifest says {self.shard['samples']}")
        if len(self.episodes) != self.shard["episodes"]:
            self.problem("counts", f"{len(self.episodes)} episodes, manifest says {self.shard['episodes']}")
        for uid, ep in self.episodes.items():
            if ep["frames"] != ep["length"]:
                self.problem(f"episode {uid}", f"{ep['frames']} samples, meta.json says {ep['length']}")
        return self

    def sample(self, key: str, members: dict[str, bytes]) -> None:
        self.samples += 1
        where = f"key {key}"
        if key in self.keys_done:
            self.problem(where, "duplicate key (its members appear in two places)")
        self.keys_done.add(key)
        if "meta.json" not in members:
            self.problem(where, "member meta.json missing")
            return
        try:
            meta = json.loads(members["meta.json"])
            schemas.validate(meta, "meta")
        except (json.JSONDecodeError, UnicodeDecodeError, schemas.SchemaError) as exc:
            self.problem(f"{where}: member meta.json", str(exc))
            return
        uid, t = meta["episode"], meta["t"]
        if key != f"{uid}_{t:06d}":
            self.problem(f"{where}: member meta.json", f"episode {uid} t {t} does not match the key")
        emb = self.embs.get(meta["embodiment"])
        if emb is None:
            self.problem(f"{where}: member meta.json", f"embodiment {meta['embodiment']!r} not in the manifest")
            return
        ep = self.episodes.get(uid)
        if ep is None:
            ep = self.episodes[uid] = {"frames": 0, "length": meta.get("episode_length", 0),
                                       "last_t": -1, "last_ts": None}
            if t != 0:
                self.problem(where, f"episode {uid} starts at t={t}, not 0")
        elif self._last_uid != uid:
            self.problem(where, f"episode {uid} is not contiguous in the shard")
        if ep["last_t"] >= 0 and t != ep["last_t"] + 1:
            self.problem(where, f"t jumps from {ep['last_t']} to {t}")
        if ep["last_ts"] is not None and meta["timestamp_ns"] <= ep["last_ts"]:
            self.problem(f"{where}: member meta.json",
                         f"timestamp_ns {meta['timestamp_ns']} does not increase (previous {ep['last_ts']})")
        ep.update(frames=ep["frames"] + 1, last_t=t, last_ts=meta["timestamp_ns"])
        self._last_uid = uid
        self.members(where, members, emb)

    def members(self, where: str, members: dict[str, bytes], emb: Embodiment) -> None:
        m, k = self.m, self.m["k"]
        expected = {f"{c}.jpg" for c in m["cameras"]} | {"state.npy", "instruction.txt", "meta.json"}
        if emb.has_action:
            expected |= {"action.npy", "action_mask.npy"}
        if m.get("privileged"):
            expected.add("privileged.npy")
        if m.get("condition"):
            expected.add("cond.npy")
        for name in sorted(expected - set(members)):
            self.problem(where, f"member {name} missing")
        extra = {n for n in members if n not in expected and not n.endswith(".emb.npy")}
        for name in sorted(extra):
            self.problem(where, f"member {name} is not part of the contract")
        arrays = {"state.npy": ((emb.state_dim,), np.float32)}
        if emb.has_action:
            arrays["action.npy"] = ((k, emb.action_dim), np.float32)
            arrays["action_mask.npy"] = ((k,), np.bool_)
        for name, (shape, dtype) in arrays.items():
            if name in members:
                self.array(where, name, members[name], shape, dtype)
        if m.get("privileged") and "privileged.npy" in members:
            self.array(where, "privileged.npy", members["privileged.npy"],
                       (m["privileged"]["tokens"], m["privileged"]["dim"]), np.float16)
        if m.get("condition") and "cond.npy" in members:
            self.condition(where, members["cond.npy"], m["condition"])
        for name in members:
            if name.endswith(".emb.npy"):
                self.array(where, name, members[name], None, np.float16)
        for cam in m["cameras"]:
            if f"{cam}.jpg" in members:
                try:
                    img = decode_jpeg(members[f"{cam}.jpg"])
                except MemberError as exc:
                    self.problem(f"{where}: member {cam}.jpg", str(exc))
                    continue
                if list(img.shape[:2]) != m["image_size"][cam]:
                    self.problem(f"{where}: member {cam}.jpg",
                                 f"{img.shape[0]}x{img.shape[1]}, manifest says {m['image_size'][cam]}")
        if "instruction.txt" in members:
            try:
                members["instruction.txt"].decode()
            except UnicodeDecodeError:
                self.problem(f"{where}: member instruction.txt", "not UTF-8")

    def condition(self, where: str, data: bytes, info: dict) -> None:
        """{key}.cond.npy: float16 [n, dim] with 1 <= n <= the manifest's tokens (variable length, no padding)."""
        self.array(where, "cond.npy", data, None, np.float16)
        try:
            shape = decode_npy(data).shape
        except Exception:  # noqa: BLE001 - array() said it already
            return
        if len(shape) != 2 or shape[1] != info["dim"] or not 1 <= shape[0] <= info["tokens"]:
            self.problem(f"{where}: member cond.npy",
                         f"shape {list(shape)}, expected [1..{info['tokens']}, {info['dim']}]")

    def array(self, where: str, name: str, data: bytes, shape, dtype) -> None:
        at = f"{where}: member {name}"
        try:
            a = decode_npy(data)
        except Exception as exc:  # noqa: BLE001 - anything np.load raises means the member is bad
            self.problem(at, f"does not decode as .npy ({exc})")
            return
        if a.dtype != dtype:
            self.problem(at, f"dtype {a.dtype}, expected {np.dtype(dtype)}")
            return
        if shape is not None and a.shape != shape:
            self.problem(at, f"shape {list(a.shape)}, expected {list(shape)}")
            return
        if a.dtype != np.bool_:
            bad = np.argwhere(~np.isfinite(a))
            if len(bad):
                self.problem(at, f"non-finite value {a[tuple(bad[0])]} at index {bad[0].tolist()}")


def _check_shard(args) -> tuple[list[str], dict[str, dict], int]:
    manifest, shard, root = args
    c = _ShardCheck(manifest, shard, Path(root)).run()
    return c.problems, {u: {"frames": e["frames"]} for u, e in c.episodes.items()}, c.samples


def validate(root: str | Path, workers: int = 1, on_shard=None) -> list[str]:
    """Every problem of the dataset at `root`, one line each; empty when it is valid."""
    root = Path(root)
    try:
        manifest = load_manifest(root)
    except DatasetError as exc:
        return [str(exc)]
    problems: list[str] = []
    for name, spec in manifest["embodiments"].items():
        if spec["name"] != name:
            problems.append(f"manifest.json: embodiment key {name} holds spec {spec['name']}")
    jobs = [(manifest, s, str(root)) for s in manifest["shards"]]
    seen: dict[str, str] = {}
    frames: dict[str, int] = {}
    samples = 0
    pool = ProcessPoolExecutor(workers) if workers > 1 else None
    try:
        results = pool.map(_check_shard, jobs) if pool else map(_check_shard, jobs)
        for shard, (shard_problems, episodes, n) in zip(manifest["shards"], results):
            problems += shard_problems
            samples += n
            for uid, e in episodes.items():
                if uid in seen:
                    problems.append(f"{shard['path']}: episode {uid} also in {seen[uid]} (episodes must not span shards)")
                seen[uid] = shard["path"]
                frames[uid] = frames.get(uid, 0) + e["frames"]
            if on_shard:
                on_shard()
    finally:
        if pool:
            pool.shutdown()
    totals = manifest["totals"]
    listed = {"shards": len(manifest["shards"]), "samples": sum(s["samples"] for s in manifest["shards"]),
              "episodes": sum(s["episodes"] for s in manifest["shards"]),
              "bytes": sum(s["bytes"] for s in manifest["shards"])}
    for name, value in listed.items():
        if totals.get(name) != value:
            problems.append(f"manifest.json: totals.{name} is {totals.get(name)}, its shards add up to {value}")
    problems += _check_episodes_table(root, seen, frames)
    if manifest["stats"] is not None:
        path = root / manifest["stats"]["path"]
        if not path.is_file():
            problems.append(f"{manifest['stats']['path']}: recorded in the manifest but missing")
        elif sha256_file(path) != manifest["stats"]["sha256"]:
            problems.append(f"{manifest['stats']['path']}: sha256 differs from the manifest's")
    return problems


def _check_episodes_table(root: Path, seen: dict[str, str], frames: dict[str, int]) -> list[str]:
    try:
        rows = [r for r in read_episodes(root) if r["status"] == "ok"]
    except DatasetError as exc:
        return [str(exc)]
    except Exception as exc:  # noqa: BLE001 - pyarrow raises many kinds for a bad file
        return [f"{root / 'episodes.parquet'}: unreadable ({exc})"]
    problems = []
    counts = Counter(r["uid"] for r in rows)
    problems += [f"episodes.parquet: episode {u} listed {n} times" for u, n in counts.items() if n > 1]
    for r in rows:
        uid = r["uid"]
        if uid not in seen:
            problems.append(f"episodes.parquet: episode {uid} is in no shard")
        elif r["shard"] != seen[uid] and not seen[uid].endswith(r["shard"]):
            problems.append(f"episodes.parquet: episode {uid} listed in {r['shard']}, found in {seen[uid]}")
        elif r["frames"] != frames[uid]:
            problems.append(f"episodes.parquet: episode {uid} has {r['frames']} frames, shards hold {frames[uid]}")
    problems += [f"{seen[u]}: episode {u} is not in episodes.parquet" for u in seen if u not in counts]
    return problems
