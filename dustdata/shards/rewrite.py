"""A dataset written again with more members per sample: `add_members(src, out, fn)`.

    add_members("data/robot", "data/robot-priv", fn, manifest_update={"privileged": {...}})

fn(samples) gets one shard's samples in order, [(key, {suffix: bytes})], and returns one dict
{suffix: bytes} per sample: members added after the sample's own (a member of the same suffix is
replaced). Each shard goes through `*.tmp` + rename; episodes.parquet, stats.json and the
instruction table travel along; the manifest, with the new shard hashes and `manifest_update`,
is written last, so an interrupted run leaves no folder a reader takes for a dataset.
"""
from __future__ import annotations

import shutil
import tarfile
from pathlib import Path
from typing import Callable

from dustdata.progress import progress
from dustdata.shards.files import TMP_SUFFIX, HashingWriter, commit
from dustdata.shards.manifest import MANIFEST, DatasetError, load_manifest, read_episodes, write_episodes, write_manifest
from dustdata.shards.tarscan import scan
from dustdata.shards.writer import SHARD_DIR, shard_name, write_tar_member

Samples = list[tuple[str, dict[str, bytes]]]


def read_samples(path: Path, want: Callable[[str, str], bool] = lambda key, suffix: True) -> Samples:
    """A shard's samples in order: (key, {suffix: bytes}) of the members `want` accepts."""
    samples: Samples = []
    for key, suffix, data in scan(path, want):
        if not samples or samples[-1][0] != key:
            samples.append((key, {}))
        samples[-1][1][suffix] = data
    return samples


def write_shard(final: Path, samples: Samples, extra: list[dict[str, bytes]]) -> tuple[str, int]:
    """Each sample's members, then its `extra` ones (replacing any of the same suffix) -> (sha256, bytes)."""
    tmp = final.with_name(final.name + TMP_SUFFIX)
    try:
        with open(tmp, "wb") as f:
            hasher = HashingWriter(f)
            with tarfile.open(fileobj=hasher, mode="w", format=tarfile.PAX_FORMAT) as tar:
                for (key, members), added in zip(samples, extra, strict=True):
                    for suffix, data in members.items():
                        if suffix not in added:
                            write_tar_member(tar, f"{key}.{suffix}", data)
                    for suffix, data in added.items():
                        write_tar_member(tar, f"{key}.{suffix}", data)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    commit(tmp, final)
    return hasher.sha256, hasher.bytes


def add_members(src, out, fn: Callable[[Samples], list[dict[str, bytes]]], *, manifest_update: dict | None = None,
                desc: str = "rewriting shards") -> dict:
    """Write dataset `src` into the new folder `out` with fn's members added; returns the new manifest."""
    src, out = Path(src), Path(out)
    manifest = load_manifest(src)
    if out.resolve() == src.resolve():
        raise DatasetError(f"{out}: is the source dataset; write into a new folder")
    if (out / MANIFEST).exists():
        raise DatasetError(f"{out}: holds a dataset already; remove it or choose another folder")
    (out / SHARD_DIR).mkdir(parents=True, exist_ok=True)
    shards = []
    with progress(desc, total=sum(s["samples"] for s in manifest["shards"]), unit="samples") as bar:
        for i, entry in enumerate(manifest["shards"]):
            samples = read_samples(src / entry["path"])
            extra = fn(samples)
            if len(extra) != len(samples):
                raise DatasetError(f"{src / entry['path']}: {len(extra)} member sets for {len(samples)} samples")
            sha, size = write_shard(out / shard_name(i), samples, extra)
            shards.append(dict(entry, path=shard_name(i), sha256=sha, bytes=size))
            bar.advance(len(samples))
    renamed = {old["path"]: new["path"] for old, new in zip(manifest["shards"], shards)}
    write_episodes(out, [dict(r, shard=renamed.get(r["shard"], r["shard"])) for r in read_episodes(src)])
    copies = [manifest["stats"]["path"]] if manifest["stats"] else []
    if manifest["embedder"] is not None:
        copies += [manifest["embedder"]["instructions"]["path"], manifest["embedder"]["instructions"]["index"]]
    for name in copies:
        shutil.copyfile(src / name, out / name)
    new = dict(manifest, shards=shards, **(manifest_update or {}))
    new["totals"] = dict(manifest["totals"], bytes=sum(s["bytes"] for s in shards))
    new.pop("parts", None)   # a merged dataset's parts stay where they were; this one holds its own shards
    write_manifest(out, new)
    return new

