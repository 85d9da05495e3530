"""`dustdata embed --part I/N` and `--finish`: one embed split over processes, machines or GPUs.

Part I of N (0-based, as `convert --part`) embeds the shards whose index in the source manifest
is I mod N (round robin, so every part gets a share of the whole dataset's order) into OUT, at the
very paths a single-process embed writes (`shards/shard-{index:06d}.tar`). It keeps its own journal
`OUT/.parts/part-I-of-N.progress.json` (a killed part resumes shard by shard), touches no file
another part writes, and when done writes its record `OUT/.parts/part-I-of-N.json` (the embedder's
provenance, the settings, its shards with sha256, bytes and counts, the instructions it saw) in
place of the journal. It never writes the manifest.

`--finish` checks that every part 0..N-1 is done, made with the same embedder, cameras and source
as the finishing call, and that together they cover every shard exactly once; then it writes the
instruction table, episodes.parquet, stats.json and, last, the manifest, exactly as a single
process does, and removes `.parts/`: the folder is then byte-identical to a single-process embed.

Under torchrun (WORLD_SIZE > 1) rank r does part r/WORLD_SIZE on cuda:LOCAL_RANK (for --device
cuda); the ranks then gather each other's outcome over a gloo process group (a barrier that also
carries the parts' errors), and rank 0 finishes.
"""
from __future__ import annotations

import json
import logging
import os
import re
import shutil
from datetime import timedelta
from pathlib import Path

from dustdata.embed import EmbedError
from dustdata.embed import run
from dustdata.progress import progress
from dustdata.shards.files import TMP_SUFFIX, json_bytes, write_atomic
from dustdata.shards.manifest import MANIFEST, load_manifest, write_manifest
from dustdata.shards.writer import PROGRESS, SHARD_DIR, shard_name

log = logging.getLogger(__name__)

PARTS_DIR = run.PARTS_DIR
PART_FILE = re.compile(r"part-(\d+)-of-(\d+)(\.progress)?\.json")
BARRIER_TIMEOUT = timedelta(days=7)  # rank 0 waits for the slowest part; gloo's default (30 min) is too short


def parse_part(text: str) -> tuple[int, int]:
    """'I/N' (0-based, as convert's --part) -> (I, N); one clear line if it is not that."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if m is None:
        raise EmbedError(f"--part must be I/N such as 0/4 (part I of N, 0-based), got {text!r}")
    i, n = int(m.group(1)), int(m.group(2))
    if n < 1:
        raise EmbedError(f"--part {text}: N must be at least 1")
    if i >= n:
        raise EmbedError(f"--part {text}: I must be in 0..{n - 1} (parts are 0-based, as Slurm's "
                         f"SLURM_ARRAY_TASK_ID of --array=0-{n - 1})")
    return i, n


def share(i: int, n: int, shards: int) -> list[int]:
    """The source shard indices part i of n embeds: those equal to i mod n."""
    return list(range(i, shards, n))


def part_name(i: int, n: int) -> str:
    return f"part-{i}-of-{n}"


def _out_of(dataset, out, what: str) -> Path:
    if out is None or Path(out).resolve() == Path(dataset).resolve():
        raise EmbedError(f"{what} needs -o OUT: in-place embedding cannot be split (each part would rewrite "
                         f"the source's shards while the others still read its manifest); embed into a new folder")
    return Path(out)


def _found(root: Path) -> dict[tuple[int, int], set[str]]:
    """(i, n) -> {"record", "journal"} for what `root/.parts` holds."""
    found: dict[tuple[int, int], set[str]] = {}
    parts = root / PARTS_DIR
    for f in parts.iterdir() if parts.is_dir() else ():
        m = PART_FILE.fullmatch(f.name)
        if m:
            found.setdefault((int(m.group(1)), int(m.group(2))), set()).add("journal" if m.group(3) else "record")
    return found


def _same_settings(a: dict, b: dict) -> bool:
    # The source path may be mounted elsewhere on another machine: its shards' hashes identify it.
    return a["source_shards"] == b["source_shards"] and a["embedder"] == b["embedder"]


def _mismatch(label: str, theirs: dict, ours: dict, what: str) -> str:
    """How part `label`'s settings differ from `what`'s, as the first half of one line."""
    if theirs["source_shards"] != ours["source_shards"]:
        return f"part {label} was embedded from another source (its shards' hashes differ from this dataset's)"
    t, o = run._describe(theirs["embedder"]), run._describe(ours["embedder"])
    if t == o:
        t, o = "other settings (target camera, text encoder or tool version)", "these"
    return f"part {label} was embedded with {t}; {what} uses {o}"


def _check_listed(root: Path, shards: list[dict], label: str) -> None:
    for s in shards:
        path = root / s["path"]
        if not path.is_file() or path.stat().st_size != s["bytes"]:
            raise EmbedError(f"{path}: listed by part {label}, but missing or changed; re-run part {label} "
                             f"with --force")


def embed_part(dataset, out, part: str, embedder: str = "tiny", cameras: list[str] | None = None,
               batch_size: int = 32, device: str = "cpu", workers: int = 1, force: bool = False) -> dict:
    """Embed part I/N of `dataset` into `out`; returns the part's record.

    Returns the finished manifest instead where there is nothing to do: `out` is already finished
    with this embedder (or the source itself is embedded this very way, as `embed` leaves it).
    `force` redoes this part only: a done one again, one interrupted while made otherwise from the
    start (one interrupted while made this way resumes); a part never deletes a folder other parts share.
    """
    i, n = parse_part(part)
    src = Path(dataset)
    root = _out_of(src, out, "--part")
    manifest, cams = run.check_args(src, cameras, batch_size, workers)
    vision, _, record = run.load_embedders(manifest, cams, embedder, device)
    if run.source_embedded(src, manifest, record, force):
        return manifest
    finished = _prepare_part_out(root, record, i, n)
    if finished is not None:
        return finished

    label, name = f"{i}/{n}", part_name(i, n)
    settings = run.settings_of(src, manifest, record)
    done_path, journal = root / PARTS_DIR / f"{name}.json", root / PARTS_DIR / f"{name}.progress.json"
    if done_path.is_file():
        done = json.loads(done_path.read_text())
        same = _same_settings(done["settings"], settings)
        if same and not force:
            _check_listed(root, done["shards"], label)
            log.info("%s: part %s is done already; nothing to do", root, label)
            return done
        if not same and not force:
            raise EmbedError(f"{root}: {_mismatch(label, done['settings'], settings, 'this run')}; "
                             f"pass --force to redo part {label}")
        done_path.unlink()
    if journal.is_file() and not force:
        state = json.loads(journal.read_text())
        if state.get("settings") != settings:
            raise EmbedError(f"{journal}: part {label} was interrupted while embedding with other settings; "
                             f"re-run it the same way to resume, or pass --force to restart it")

    mine = share(i, n, len(manifest["shards"]))
    tmps = [root / (shard_name(j) + TMP_SUFFIX) for j in mine]  # ours only: other parts may be writing theirs
    state = run._load_journal(root, settings, force, journal=journal, tmps=tmps)
    todo = [(j, manifest["shards"][j], src / manifest["shards"][j]["path"], root / shard_name(j))
            for j in mine[len(state["shards"]):]]
    images = sum(s["samples"] for _, s, _, _ in todo) * len(cams)
    with progress(f"part {label}: embedding {len(todo)} shards", total=images, unit="images") as bar:
        run._embed_shards(todo, state, root, vision, cams, batch_size, workers, bar, journal=journal)

    result = {"part": label, "index": i, "count": n, "settings": settings, "embedder": record,
              "shards": [dict(s, index=j) for j, s in zip(mine, state["shards"], strict=True)],
              "instructions": state["instructions"],
              "run": {"batch_size": batch_size, "device": device, "workers": workers}}
    write_atomic(done_path, json_bytes(result))  # the part is done once this exists
    journal.unlink()
    return result


def _prepare_part_out(root: Path, record: dict, i: int, n: int) -> dict | None:
    """Make `root` ready for part i of n (other parts may be doing the same right now)."""
    if root.exists() and not root.is_dir():
        raise EmbedError(f"{root}: exists and is not a folder")
    if (root / MANIFEST).is_file():
        finished = load_manifest(root)
        if run.provenance_of(finished["embedder"]) == record:
            log.info("%s: already finished with %s; nothing to do", root, record["name"])
            return finished
        raise EmbedError(f"{root}: already holds a finished dataset made otherwise; a part never deletes a folder "
                         f"other parts share: remove it or choose a new folder")
    if (root / PROGRESS).is_file():
        raise EmbedError(f"{root}: holds an interrupted single-process embed (or conversion); resume it that way, "
                         f"or choose another folder for the parts")
    if root.is_dir() and any(root.iterdir()) and not (root / PARTS_DIR).is_dir():
        raise EmbedError(f"{root}: folder is not empty and holds no dataset; choose an empty or new folder")
    others = sorted({m for (_, m) in _found(root)} - {n})
    if others:
        raise EmbedError(f"{root}: holds the parts of a split into {others[0]} ({PARTS_DIR}/"
                         f"{part_name(0, others[0])}...); this run splits into {n}: use --part {i}/{others[0]}, "
                         f"or a new folder")
    (root / PARTS_DIR).mkdir(parents=True, exist_ok=True)  # first: it tells other parts the folder is ours
    (root / SHARD_DIR).mkdir(exist_ok=True)
    return None


def finish_parts(dataset, out, embedder: str = "tiny", cameras: list[str] | None = None, batch_size: int = 32,
                 device: str = "cpu", workers: int = 1, force: bool = False) -> dict:
    """Check the parts in `out` and write what a single-process embed writes last; returns the manifest.

    The arguments are those the parts ran with (`batch_size` and `workers` are only checked):
    a part made with another embedder, other cameras or another source is refused, naming it.
    """
    src = Path(dataset)
    root = _out_of(src, out, "--finish")
    manifest, cams = run.check_args(src, cameras, batch_size, workers)
    _, text, record = run.load_embedders(manifest, cams, embedder, device)
    if run.source_embedded(src, manifest, record, force):
        return manifest
    parts_dir = root / PARTS_DIR
    if (root / MANIFEST).is_file():
        finished = load_manifest(root)
        if run.provenance_of(finished["embedder"]) != record:
            raise EmbedError(f"{root}: already holds a finished dataset made otherwise; remove it or choose "
                             f"a new folder")
        shutil.rmtree(parts_dir, ignore_errors=True)  # a finish killed after its manifest left them
        log.info("%s: already finished with %s; nothing to do", root, record["name"])
        return finished

    found = _found(root)
    if not found:
        raise EmbedError(f"{root}: no parts to finish (no {PARTS_DIR}/part-I-of-N.json); run "
                         f"`dustdata embed DATASET -o {root} --part I/N` for every I of N first")
    counts = sorted({n for (_, n) in found})
    if len(counts) > 1:
        raise EmbedError(f"{root}: holds parts of splits into {' and '.join(map(str, counts))} "
                         f"({', '.join(part_name(i, n) for i, n in sorted(found))}); keep one split")
    n = counts[0]
    missing = [i for i in range(n) if "record" not in found.get((i, n), set())]
    if missing:
        said = [f"{i}/{n}" + (" (interrupted: re-run it to resume)" if (i, n) in found else "") for i in missing]
        raise EmbedError(f"{root}: {len(missing)} of {n} parts not done: {', '.join(said)}; run them, then "
                         f"--finish again")

    settings = run.settings_of(src, manifest, record)
    owner: dict[int, str] = {}
    shards: dict[int, dict] = {}
    texts: set[str] = set()
    for i in range(n):
        label = f"{i}/{n}"
        rec = json.loads((parts_dir / f"{part_name(i, n)}.json").read_text())
        if not _same_settings(rec["settings"], settings):
            raise EmbedError(f"{root}: {_mismatch(label, rec['settings'], settings, 'this --finish')}; re-run "
                             f"part {label} with this call's options and --force, or finish with that part's")
        for s in rec["shards"]:
            j = s["index"]
            if j in owner:
                raise EmbedError(f"{root}: shard {j} is covered by parts {owner[j]} and {label}")
            owner[j] = label
            shards[j] = {k: v for k, v in s.items() if k != "index"}
        texts |= set(rec["instructions"])
    uncovered = [j for j in range(len(manifest["shards"])) if j not in owner]
    extra = sorted(set(owner) - set(range(len(manifest["shards"]))))
    if uncovered or extra:
        which = f"shard {uncovered[0]} is covered by no part" if uncovered else f"shard {extra[0]} is not in the source"
        raise EmbedError(f"{root}: {which} (of {len(manifest['shards'])} source shards); re-run the parts")
    ordered = [shards[j] for j in range(len(manifest["shards"]))]
    for j, s in enumerate(ordered):
        _check_listed(root, [s], owner[j])
    for tmp in (root / SHARD_DIR).glob("*" + TMP_SUFFIX):
        tmp.unlink()  # every part is done: what is left is a killed writer's

    info = run._write_instructions(root, text, sorted(texts), batch=run.TEXT_BATCH)
    new = dict(manifest, shards=ordered, embedder=dict(record, instructions=info))
    new["totals"] = dict(manifest["totals"], bytes=sum(s["bytes"] for s in ordered))
    run._copy_metadata(src, root, manifest, new)
    write_manifest(root, new)
    shutil.rmtree(parts_dir)
    return new


def torchrun_env() -> tuple[int, int, int] | None:
    """(rank, world size, local rank) when started by torchrun with more than one process, else None."""
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if world <= 1:
        return None
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def embed_distributed(dataset, out, rank: int, world: int, local_rank: int = 0, device: str = "cpu",
                      **kwargs) -> dict:
    """Rank `rank` embeds part rank/world (on cuda:local_rank for device "cuda"); rank 0 then finishes.

    Returns the part's record on ranks > 0 and the manifest on rank 0. The ranks meet over a gloo
    process group (created here unless one exists): a barrier that also carries each part's error,
    so a failed part stops the others with one line instead of leaving rank 0 waiting.
    """
    import torch.distributed as dist

    _out_of(dataset, out, "torchrun")
    dev = f"cuda:{local_rank}" if device == "cuda" else device
    own = not dist.is_initialized()
    if own:
        dist.init_process_group("gloo", rank=rank, world_size=world, timeout=BARRIER_TIMEOUT)
    try:
        error: BaseException | None = None
        try:
            result = embed_part(dataset, out, f"{rank}/{world}", device=dev, **kwargs)
        except Exception as exc:  # told to the others first, then raised
            error = exc
        errors: list = [None] * world
        dist.all_gather_object(errors, None if error is None else f"{type(error).__name__}: {error}")
        if error is not None:
            raise error
        failed = [f"{r}/{world}" for r, e in enumerate(errors) if e]
        if failed:
            raise EmbedError(f"{out}: part {', '.join(failed)} failed (its rank said why); re-run the same "
                             f"command to resume")
        if rank != 0:
            return result
        return finish_parts(dataset, out, device=dev, **kwargs)
    finally:
        if own:
            dist.destroy_process_group()


def cli(args, cameras: list[str] | None) -> dict | None:
    """`dustdata embed` with --part, --finish or under torchrun: the manifest when this process finished
    (the caller reports it as a single-process embed's), None when it only ran a part (reported here)."""
    env = torchrun_env()
    if args.part is not None and args.finish:
        raise EmbedError("--part and --finish exclude each other: run every part with --part I/N, then "
                         "once --finish")
    if env is not None and (args.part is not None or args.finish):
        raise EmbedError(f"under torchrun (WORLD_SIZE={env[1]}) the ranks take the parts themselves and rank 0 "
                         f"finishes: drop --part/--finish")
    kwargs = dict(embedder=args.embedder, cameras=cameras, batch_size=args.batch_size, workers=args.workers,
                  force=args.force)
    if args.finish:
        return finish_parts(args.dataset, args.out, device=args.device, **kwargs)
    if env is not None:
        rank, world, local = env
        result = embed_distributed(args.dataset, args.out, rank, world, local, device=args.device, **kwargs)
        label = f"{rank}/{world}"
    else:
        result = embed_part(args.dataset, args.out, args.part, device=args.device, **kwargs)
        label = "/".join(map(str, parse_part(args.part)))
    if "format" in result:  # a manifest: finished here, or nothing to do
        return result
    cams = len(result["embedder"]["cameras"])
    samples = sum(s["samples"] for s in result["shards"])
    print(f"{args.out}: part {label}: {len(result['shards'])} shards ({samples} samples x {cams} cameras) embedded "
          f"with {result['embedder']['name']}"
          + ("" if env is not None else f"; once every part is done: dustdata embed {args.dataset} -o {args.out} "
                                        f"--finish (with the same options)"))
    return None
