"""`dustdata embed`: add frozen, 2x2-pooled vision embeddings to every sample, and an instruction table.

Each shard is read, its frames are decoded in a thread pool while the encoder runs on earlier
batches, and the shard is written again with `{key}.{camera}.emb.npy` right after each sample's
other members: into a new dataset folder (-o) or in place, each shard through `*.tmp` + rename.
A journal lists the finished shards, so an interrupted run resumes and ends byte-identical to an
uninterrupted one (batches never cross a shard, so a shard's bytes do not depend on where a run
stopped). The manifest, written last, records the embedder's provenance, the cameras embedded,
the target camera and the instruction table (`instructions.safetensors` + `instructions.json`).
`dustdata.embed.parts` splits the same work over processes or machines (--part I/N, --finish, torchrun).
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from dustdata.embed import EmbedError, load_text, load_vision
from dustdata.progress import progress
from dustdata.samples import MemberError, decode_jpeg, encode_npy
from dustdata.shards.files import TMP_SUFFIX, json_bytes, sha256_file, write_atomic
from dustdata.shards.manifest import EPISODES, MANIFEST, DatasetError, load_manifest, read_episodes, write_episodes, \
    write_manifest
from dustdata.shards.rewrite import Samples, read_samples, write_shard
from dustdata.shards.writer import PROGRESS, SHARD_DIR, shard_name

log = logging.getLogger(__name__)

INSTRUCTIONS = "instructions.safetensors"
INSTRUCTION_INDEX = "instructions.json"
EMB_SUFFIX = ".emb.npy"
PARTS_DIR = ".parts"  # a split embed's per-part journals and records (dustdata.embed.parts)
TEXT_BATCH = 256


def provenance_of(embedder: dict | None) -> dict | None:
    """What makes two embeddings comparable: the manifest's `embedder` less its instruction table."""
    return None if embedder is None else {k: v for k, v in embedder.items() if k != "instructions"}


def target_camera(manifest: dict, cameras: list[str]) -> str:
    """The world-model target: the first embodiment's first embedded camera, else the first embedded."""
    first = next(iter(manifest["embodiments"].values()))
    return next((c for c in first.get("cameras", []) if c in cameras), cameras[0])


def embed(dataset, out=None, embedder: str = "tiny", cameras: list[str] | None = None, batch_size: int = 32,
          device: str = "cpu", workers: int = 1, force: bool = False) -> dict:
    """Embed `dataset` into `out` (a new folder) or in place; returns the new manifest.

    A dataset already embedded with the same provenance is left as it is (its manifest is
    returned); one embedded with another is refused unless `force`.
    """
    src = Path(dataset)
    manifest, cams = check_args(src, cameras, batch_size, workers)
    in_place = out is None or Path(out).resolve() == src.resolve()
    root = src if in_place else Path(out)
    if in_place:
        outside = [s["path"] for s in manifest["shards"]
                   if Path(s["path"]).is_absolute() or ".." in Path(s["path"]).parts]
        if outside:
            raise EmbedError(f"{src}: shard {outside[0]} lies outside the dataset folder (a merged dataset "
                             f"referencing its parts); embed into a new folder with -o")

    vision, text, record = load_embedders(manifest, cams, embedder, device)
    if source_embedded(src, manifest, record, force):
        return manifest
    if not in_place:
        done = _prepare_out(root, record, force)
        if done is not None:
            return done

    settings = settings_of(src, manifest, record)
    state = _load_journal(root, settings, force)
    todo = [(i, s, src / s["path"], root / (s["path"] if in_place else shard_name(i)))
            for i, s in enumerate(manifest["shards"]) if i >= len(state["shards"])]
    images = sum(s["samples"] for _, s, _, _ in todo) * len(cams)
    with progress(f"embedding {len(todo)} shards", total=images, unit="images") as bar:
        _embed_shards(todo, state, root, vision, cams, batch_size, workers, bar)

    info = _write_instructions(root, text, sorted(state["instructions"]), batch=TEXT_BATCH)
    new = dict(manifest, shards=state["shards"], embedder=dict(record, instructions=info))
    new["totals"] = dict(manifest["totals"], bytes=sum(s["bytes"] for s in state["shards"]))
    if not in_place:
        _copy_metadata(src, root, manifest, new)
    write_manifest(root, new)
    (root / PROGRESS).unlink()
    return new


def check_args(src: Path, cameras: list[str] | None, batch_size: int, workers: int) -> tuple[dict, list[str]]:
    """The source's manifest and the cameras to embed, once the arguments are checked."""
    manifest = load_manifest(src)
    cams = list(cameras) if cameras else list(manifest["cameras"])
    for cam in cams:
        if cam not in manifest["cameras"]:
            raise EmbedError(f"{src}: no camera {cam!r} in this dataset (it has {', '.join(manifest['cameras'])})")
    if batch_size < 1 or workers < 1:
        raise EmbedError(f"--batch-size and --workers must be at least 1, got {batch_size} and {workers}")
    return manifest, cams


def load_embedders(manifest: dict, cams: list[str], embedder: str, device: str) -> tuple:
    """(vision, text, record): the encoders and the provenance record the manifest will hold."""
    vision, text = load_vision(embedder, device), load_text(device)
    record = json.loads(json.dumps({"name": vision.name, **vision.provenance(), "cameras": cams,
                                    "target_camera": target_camera(manifest, cams), "text": text.provenance()}))
    return vision, text, record


def source_embedded(src: Path, manifest: dict, record: dict, force: bool) -> bool:
    """True if the source is already embedded this very way; refuses another way unless `force`."""
    if manifest["embedder"] is None or force:
        return False
    if provenance_of(manifest["embedder"]) == record:
        log.info("%s: already embedded with %s; nothing to do", src, record["name"])
        return True
    raise EmbedError(f"{src}: already embedded with {_describe(manifest['embedder'])}; this run would use "
                     f"{_describe(record)}; pass --force to replace the embeddings")


def settings_of(src: Path, manifest: dict, record: dict) -> dict:
    """What a journal must match to be resumed: the source, its shards' hashes and the embedder."""
    return {"source": str(src.resolve()), "source_shards": [s["sha256"] for s in manifest["shards"]],
            "embedder": record}


def _describe(record: dict) -> str:
    return (f"{record.get('name')} ({record.get('model')}, weights {str(record.get('weights_sha256'))[:12]}, "
            f"cameras {','.join(record.get('cameras', []))})")


def _prepare_out(root: Path, record: dict, force: bool) -> dict | None:
    """Make `root` ready for a new embedded dataset; the manifest if it already holds this very result."""
    if root.exists() and not root.is_dir():
        raise EmbedError(f"{root}: exists and is not a folder")
    if (root / MANIFEST).is_file():
        finished = load_manifest(root)
        if provenance_of(finished["embedder"]) == record and not force:
            log.info("%s: already embedded with %s; nothing to do", root, record["name"])
            return finished
        if not force:
            raise EmbedError(f"{root}: already holds a dataset; choose a new folder or pass --force to replace it")
        shutil.rmtree(root)
    elif (root / PARTS_DIR).is_dir():
        raise EmbedError(f"{root}: holds the parts of a split embed (--part I/N); finish it with --finish, "
                         f"or choose another folder")
    elif root.is_dir() and any(root.iterdir()) and not (root / PROGRESS).is_file():
        # Never delete what we did not write, --force or not.
        raise EmbedError(f"{root}: folder is not empty and holds no dataset; choose an empty or new folder")
    (root / SHARD_DIR).mkdir(parents=True, exist_ok=True)
    return None


def _load_journal(root: Path, settings: dict, force: bool, journal: Path | None = None,
                  tmps: list[Path] | None = None) -> dict:
    """The journal (default root/PROGRESS) to resume from, or a new one; the `tmps` (default: every
    `shards/*.tmp`) an interrupted writer left are removed. A part passes its own journal and tmps."""
    journal = root / PROGRESS if journal is None else journal
    state = json.loads(journal.read_text()) if journal.is_file() else None
    if state is not None and state.get("settings") != settings:
        if not force:
            raise EmbedError(f"{root}: holds an interrupted embed or conversion with other settings; re-run it "
                             f"the same way to resume, or pass --force")
        state = None
    if state is not None:
        log.info("%s: resuming after %d embedded shards", root, len(state["shards"]))
        for shard in state["shards"]:
            path = root / shard["path"]
            if not path.is_file() or path.stat().st_size != shard["bytes"]:
                raise EmbedError(f"{path}: listed as embedded by the interrupted run, but missing or changed; "
                                 f"pass --force to start over")
    state = state or {"settings": settings, "shards": [], "instructions": []}
    write_atomic(journal, json_bytes(state))  # from here on a re-run resumes
    for tmp in (root / SHARD_DIR).glob("*" + TMP_SUFFIX) if tmps is None else tmps:
        tmp.unlink(missing_ok=True)
    return state


def _read_samples(path: Path) -> Samples:
    """A shard's samples in order, less any earlier embeddings."""
    try:
        return read_samples(path, lambda k, s: not s.endswith(EMB_SUFFIX))
    except DatasetError as exc:
        raise EmbedError(str(exc)) from None


def _decode(path: Path, cam: str, keys: list[str], jpegs: list[bytes]) -> np.ndarray:
    frames = []
    for key, data in zip(keys, jpegs):
        try:
            frames.append(decode_jpeg(data))
        except MemberError as exc:
            raise EmbedError(f"{path}: key {key}: member {cam}.jpg: {exc}") from None
    if len({f.shape for f in frames}) > 1:
        raise EmbedError(f"{path}: camera {cam}: frames of different sizes in one shard (keys {keys[0]}..{keys[-1]})")
    return np.stack(frames)


def _batches(path: Path, samples: list, cams: list[str], batch_size: int, pool: ThreadPoolExecutor):
    """(camera, decoding future) per batch of one shard; the decoding starts now, in the pool."""
    for cam in cams:
        name = f"{cam}.jpg"
        frames = []
        for key, members in samples:
            data = members.get(name)
            if data is None:
                raise EmbedError(f"{path}: key {key}: member {name} missing")
            frames.append((key, data))
        for b in range(0, len(frames), batch_size):
            chunk = frames[b:b + batch_size]
            yield cam, pool.submit(_decode, path, cam, [k for k, _ in chunk], [d for _, d in chunk])


def _jobs(todo: list, cams: list[str], batch_size: int, pool: ThreadPoolExecutor):
    """The run as a stream: ("batch", camera, future) for every batch, then ("shard", job, samples)."""
    for job in todo:
        samples = _read_samples(job[2])
        for cam, future in _batches(job[2], samples, cams, batch_size, pool):
            yield "batch", cam, future
        yield "shard", job, samples


def _embed_shards(todo: list, state: dict, root: Path, vision, cams: list[str], batch_size: int, workers: int,
                  bar, journal: Path | None = None) -> None:
    """Decode (pool threads), encode (this thread) and write (one writer thread) at the same time."""
    import torch

    ahead: deque = deque()
    pooled: dict[str, list[np.ndarray]] = {c: [] for c in cams}
    seen, t0, written = 0, time.perf_counter(), [None]
    pool = ThreadPoolExecutor(workers, thread_name_prefix="dustdata-decode")
    writer = ThreadPoolExecutor(1, thread_name_prefix="dustdata-write")

    def step() -> None:
        nonlocal seen
        kind, what, payload = ahead.popleft()
        if kind == "batch":
            frames = payload.result()
            pooled[what].append(np.asarray(vision.pooled(frames), np.float16))
            seen += len(frames)
            bar.update(completed=seen, description=f"embedding {seen / (time.perf_counter() - t0):.0f} img/s")
            return
        embs = {c: np.concatenate(pooled.pop(c)) for c in cams}
        pooled.update({c: [] for c in cams})
        if written[0] is not None:
            written[0].result()  # one shard in the writer at a time: its errors surface here
        written[0] = writer.submit(_finish_shard, what, payload, embs, cams, state, root, journal)

    try:
        with torch.inference_mode():
            # Keep `workers + 1` batches decoding ahead of the one the encoder is on.
            for job in _jobs(todo, cams, batch_size, pool):
                ahead.append(job)
                while len(ahead) > workers + 1 or (ahead and ahead[0][0] == "shard" and len(ahead) > 1):
                    step()
            while ahead:
                step()
        if written[0] is not None:
            written[0].result()
    finally:
        for kind, _, future in ahead:
            if kind == "batch":
                future.cancel()
        pool.shutdown(wait=True, cancel_futures=True)
        writer.shutdown(wait=True)


def _finish_shard(job, samples: list, embs: dict, cams: list[str], state: dict, root: Path,
                  journal: Path | None = None) -> None:
    """Write one shard, then record it in the journal (in the writer thread, shards in order)."""
    _, entry, _, final = job
    sha, size = _write_shard(final, samples, embs, cams)
    state["shards"].append(dict(entry, path=str(final.relative_to(root)), sha256=sha, bytes=size))
    texts = {m["instruction.txt"].decode("utf-8", "replace") for _, m in samples if "instruction.txt" in m}
    state["instructions"] = sorted(set(state["instructions"]) | texts)
    write_atomic(root / PROGRESS if journal is None else journal, json_bytes(state))


def _write_shard(final: Path, samples: Samples, embs: dict[str, np.ndarray], cams: list[str]) -> tuple[str, int]:
    return write_shard(final, samples, [{f"{cam}{EMB_SUFFIX}": encode_npy(embs[cam][j]) for cam in cams}
                                        for j in range(len(samples))])


def _write_instructions(root: Path, text, texts: list[str], batch: int) -> dict:
    """One row per unique instruction, in sorted order: sentence vector, token states and mask."""
    from safetensors.numpy import save

    parts = [text.embed(texts[i:i + batch]) for i in range(0, len(texts), batch)]
    length = max(p["tokens"].shape[1] for p in parts)
    tokens = np.zeros((len(texts), length, parts[0]["tokens"].shape[2]), np.float16)
    mask = np.zeros((len(texts), length), np.bool_)
    row = 0
    for p in parts:
        n, L = p["mask"].shape
        tokens[row:row + n, :L], mask[row:row + n, :L] = p["tokens"], p["mask"]
        row += n
    sentence = np.concatenate([np.asarray(p["sentence"], np.float32) for p in parts])
    write_atomic(root / INSTRUCTIONS, save({"sentence": sentence, "tokens": tokens, "mask": mask}))
    write_atomic(root / INSTRUCTION_INDEX, json_bytes({t: i for i, t in enumerate(texts)}))
    return {"path": INSTRUCTIONS, "sha256": sha256_file(root / INSTRUCTIONS), "index": INSTRUCTION_INDEX,
            "index_sha256": sha256_file(root / INSTRUCTION_INDEX), "count": len(texts)}


def _copy_metadata(src: Path, root: Path, manifest: dict, new: dict) -> None:
    """episodes.parquet (shard paths renamed where they changed) and stats.json travel to the new folder."""
    renamed = {old["path"]: s["path"] for old, s in zip(manifest["shards"], new["shards"])}
    rows = read_episodes(src)
    if any(r["shard"] is not None and renamed.get(r["shard"], r["shard"]) != r["shard"] for r in rows):
        write_episodes(root, [dict(r, shard=renamed.get(r["shard"], r["shard"])) for r in rows])
    else:
        shutil.copyfile(src / EPISODES, root / EPISODES)
    if manifest["stats"] is not None:
        shutil.copyfile(src / manifest["stats"]["path"], root / manifest["stats"]["path"])
    if "parts" in manifest:
        new["parts"] = [os.path.relpath(src / p, root) for p in manifest["parts"]]


def join_instructions(parts: list[tuple[Path, dict]], out: Path) -> dict:
    """The union of embedded datasets' instruction tables, for `dustdata merge` (same text embedder)."""
    from safetensors.numpy import load_file

    rows: dict[str, tuple] = {}
    for path, m in parts:
        info = m["embedder"]["instructions"]
        table = load_file(path / info["path"])
        for text, i in json.loads((path / info["index"]).read_text()).items():
            n = int(table["mask"][i].sum())
            rows.setdefault(text, (table["sentence"][i], table["tokens"][i, :n], table["mask"][i, :n]))
    texts = sorted(rows)
    return _write_instructions(out, _Table(rows), texts, batch=max(len(texts), 1))


class _Table:
    """Rows already embedded, served through the TextEmbedder's `embed` shape (one padded batch)."""

    def __init__(self, rows: dict[str, tuple]):
        self.rows = rows

    def embed(self, texts: list[str]) -> dict:
        length = max(len(self.rows[t][2]) for t in texts)
        dim = self.rows[texts[0]][1].shape[-1]
        tokens = np.zeros((len(texts), length, dim), np.float16)
        mask = np.zeros((len(texts), length), np.bool_)
        for i, t in enumerate(texts):
            n = len(self.rows[t][2])
            tokens[i, :n], mask[i, :n] = self.rows[t][1], self.rows[t][2]
        return {"tokens": tokens, "mask": mask, "sentence": np.stack([self.rows[t][0] for t in texts])}
