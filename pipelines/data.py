"""Training batches from embedded datasets: the batch contract between pipelines and dust_model.

    spec = MixtureSpec.from_config([{"path": "data/franka", "weight": 3.0}, {"path": "data/video"}],
                                   vision_grid=4, max_text_tokens=16)
    info = spec.info()                                   # dims, embodiments, layout, normalizer
    loader = make_loader(spec, batch_size=32, num_workers=2, seed=0)
    state = loader_state(loader, batches_consumed=n)     # saved with a checkpoint
    loader = make_loader(spec, resume=state)             # the batches an unbroken run would give next

A batch is a dict of torch tensors, plus `keys` (the sample keys):

    cond        float32 [B, N_c, D_c]  condition tokens Phi_t (layout: pipelines/condition.py)
    cond_mask   bool    [B, N_c]
    state       float32 [B, d_s]       normalized, zero-padded to the mixture's largest state
    state_mask  bool    [B, d_s]       the embodiment's real state dims
    action      float32 [B, k, d_a]    normalized chunk A_t, zero-padded; zeros without action
    action_mask bool    [B, k, d_a]    real dims x real chunk steps; all False without action
    future      float32 [B, N_v, D_v]  target-camera tokens of sample t+k of the same episode
    future_mask bool    [B]            has a future (every sample of an episode does: the last k
                                       pair with the episode's last frame)
    embodiment  int64   [B]            registry id
    pixels      uint8   [B, n_cams, S, S, 3]  only with a learned frame encoder (`pixels=(S, keypoints)`): each
                                       layout camera's current frame resized to S x S (zeros where a sample
                                       lacks the camera; its condition rows are then masked), shifted by up
                                       to `shift` pixels (edge-padded random crop, per frame) when shift > 0

The stream is a pure function of (seed, batch index) for one mixture and loader settings (batch size,
shuffle, world size, workers):
- Each mixture entry (a source) has an endless shard sequence: pass p is a permutation of its shards
  drawn from (seed, p), dealt round-robin to the readers (rank x worker), so within a pass each shard
  is read by one reader of one rank.
- A reader takes its shards in blocks of whole shards holding at least `shuffle` samples, pairs sample
  t with t+k of its episode inside the shard (episodes never span shards), and emits the block in a
  permutation drawn from (seed, reader, block). This is the shuffle: it sees whole episodes, so
  pairing needs no window across blocks.
- Each sample of a batch picks its source by weight from the reader's own random stream.
Every count involved comes from the manifests, so resuming at batch n skips whole blocks without
reading them; only the block it lands in is read. In `embedded` mode only the `.emb.npy`, `.npy`,
instruction and meta members are decoded, never a JPEG; `live` mode decodes the JPEGs and runs the
frozen tower in the loader instead. `vlm` reads each sample's precomputed VLM token states
(`.cond.npy`, dustdata/embed/vlm.py) as the whole condition; `vlm_live` runs the frozen VLM in the
loader on the layout cameras' JPEGs and the instruction instead. Both read the world-model target from
the target camera's `.emb.npy`. With `pixels` the layout cameras' JPEGs are decoded and resized for the
model's own frame encoder; the world-model target is still the target camera's `.emb.npy`.
A local shard is read with dustdata's ustar scanner (dustdata/shards/tarscan.py), a URL or `pipe:` shard
through webdataset's tar stream; both give the same samples. A shard that fails to read, disagrees with
its manifest or holds a cut episode is skipped, counted (`loader.dataset.corrupt_shards`) and logged;
its block's positions are filled from the block's other shards (or, if none reads, the next block's),
so every later position stays where it was.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import multiprocessing
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from dustdata.embodiment import Embodiment
from dustdata.samples import decode_jpeg, decode_npy
from dustdata.shards.manifest import DatasetError
from dustdata.shards.reader import Dataset, ErrorPolicy
from dustdata.shards.rewrite import read_samples
from pipelines.condition import EMBEDDED_GRID, ConditionLayout, build_condition, frame_pixels, pool_grid, \
    scene_condition, vlm_condition
from pipelines.normalize import Normalizer, combine

log = logging.getLogger(__name__)

CONDITIONS = ("embedded", "live", "privileged", "vlm", "vlm_live")
VLM_CONDITIONS = ("vlm", "vlm_live")
SCENE_MEMBER = "privileged.npy"
COND_MEMBER = "cond.npy"
DEFAULT_SHUFFLE = 1000
ENTRY_KEYS = {"path", "weight", "shards", "subset", "starts", "decisions", "actions"}
# What makes two datasets' embeddings one space: the tower's weights and output, and the text model's.
VISION_KEYS = ("name", "weights_sha256", "dim", "pooling", "tokens", "input_size")


class LoaderError(ValueError):
    """A mixture or a loader setting is refused; one line naming the dataset and what to run."""


# -- the mixture ---------------------------------------------------------------------------------------


@dataclass
class _Dataset:
    """What the loader needs of one dataset folder; plain data, so it travels to worker processes."""
    root: str
    urls: list[str]
    samples: list[int]
    sha256: list[str]
    k: int
    cameras: list[str]       # cameras with tokens (embedded ones, or all in live mode)
    target: str              # the world-model target camera
    embodiments: dict[str, dict]
    embedder: dict | None
    stats: str | None        # stats.json, if `dustdata stats` ran
    privileged: dict | None = None   # the manifest's scene-state description, if annotated
    condition: dict | None = None    # the manifest's precomputed VLM condition, if any
    all_cameras: list[str] = field(default_factory=list)   # every camera of the dataset (its JPEGs)
    episodes: list[int] = field(default_factory=list)      # episodes of each shard (the manifest's)

    @property
    def instructions(self) -> tuple[str, str]:
        """The instruction table and its index (embedded mode)."""
        info = self.embedder["instructions"]
        return info["path"], info["index"]


@dataclass
class _Source:
    datasets: list[_Dataset]
    weight: float
    starts: int = 0   # > 0: only each episode's first `starts` samples (t < starts) are drawn
    actions: bool = True   # False: its samples' actions leave the batch (masked): the world-model loss only
    decisions: int = 0     # > 0: only the first `decisions` samples after each decision point are drawn
    drawn: dict[str, frozenset] | None = None   # with `decisions`: shard URL -> the keys drawn from it

    def shard_sizes(self) -> list[tuple[_Dataset, int, int]]:
        """(dataset, shard, samples this source draws from it), from the manifests alone: with `starts`, each
        episode's first `starts` samples (an episode shorter than that gives fewer; a block's positions then wrap
        over the rows it has, as over a corrupt shard's); with `decisions`, the keys read at set-up."""
        if self.drawn is not None:
            return [(d, i, len(self.drawn[d.urls[i]])) for d in self.datasets for i in range(len(d.samples))]
        return [(d, i, d.episodes[i] * self.starts if self.starts else n)
                for d in self.datasets for i, n in enumerate(d.samples)]

    def rows(self, url: str, part: "_Part") -> np.ndarray:
        """The rows of a shard's part this source draws: all, each episode's first `starts`, or the drawn keys."""
        if self.drawn is not None:
            keep = self.drawn[url]
            return np.array([i for i, k in enumerate(part.keys) if k in keep], np.int64)
        return np.flatnonzero(part.t < self.starts) if self.starts else np.arange(len(part.keys))


@dataclass
class MixtureSpec:
    """A validated mixture: sources with weights, the condition layout and the normalizer."""
    sources: list[_Source]
    k: int
    state_dim: int                                # d_s, d_a: what state and action are padded to
    action_dim: int
    layout: ConditionLayout
    normalizer: Normalizer
    condition: str = "embedded"
    vision: str | None = None                     # the tower's spec, live mode
    embedder: dict = field(default_factory=dict)  # provenance of the vision tower and the text model
    vlm: dict | None = None                       # provenance of the VLM condition (vlm, vlm_live), with `tokens`
    shift: int = 0                                # learned frame encoder: random shift augmentation (pixels)
    trim_end: int = 0                             # the actions of each episode's last trim_end control steps are
                                                  # masked out of every chunk (a recording's tail after the task)
    action_norm: str = "spec"                     # the continuous action dims' mode (normalize.ACTION_NORMS)

    @classmethod
    def from_config(cls, entries: list[dict], *, k: int | None = None, vision_grid: int = EMBEDDED_GRID,
                    max_text_tokens: int = 16, cameras: list[str] | None = None, condition: str = "embedded",
                    vision: str | None = None, max_state_dim: int = 0, max_action_dim: int = 0,
                    vlm: str | None = None, vlm_layer: int | None = None, trust_remote_code: bool = False,
                    action_frame: str = "absolute", pixels: tuple[int, int] | None = None,
                    shift: int = 0, trim_end: int = 0, action_norm: str = "spec") -> "MixtureSpec":
        """entries: [{"path": dir or [dirs], "weight": w (default 1), "shards": [urls] (optional),
        "subset": [shard indices] (optional), "starts": n (optional), "actions": false (optional)}, ...].

        An entry's datasets share its weight (their shards are pooled). `shards` replaces one dataset's
        shard files by URLs webdataset opens (`pipe:...`, `file:...`), one per manifest shard, in order.
        `subset = [i, ...]` draws only those of one dataset's shards (0-based indices into the manifest's
        `shards`; episodes.parquet names each episode's shard): listed beside the same dataset's whole entry,
        it oversamples some tasks or episodes, e.g. the shards that hold the hardest task's demos.
        `starts = n` draws only each episode's first n samples (t < n): listed beside the same datasets' whole
        entry, it oversamples the steps where a policy makes its choice (which object the instruction names)
        with more samples rather than a louder loss (`start_weight`).
        `decisions = n` draws the first n samples after every decision point: each episode's start, as `starts`
        does, and each step where a binary action command (a gripper) changes, where the next choice is made
        (after a grasp, where to carry the object). It reads the local shards' actions once, at set-up.
        `actions = false` masks the entry's actions out of every batch: its samples train the world model (and
        the condition's reading of their frames) as action-free video does, and no action loss; e.g. a human
        hand's recordings, whose retargeted actions are another embodiment's.
        cameras: which cameras' tokens enter the condition (default: every camera with tokens).
        condition: "embedded" reads `.emb.npy`; "live" runs the tower `vision` (a load_vision spec) on
        the JPEGs in the loader; "privileged" reads each sample's ground-truth scene tokens
        (`.privileged.npy`, the manifest's `privileged`) as the whole condition, no frames or text (the
        world-model target is still the embedded target camera); "vlm" reads each sample's precomputed VLM
        token states (`.cond.npy`, the manifest's `condition`: `dustdata embed --condition vlm:DIR`);
        "vlm_live" runs the VLM `vlm` (a local folder; `vlm_layer`, `trust_remote_code`) in the loader on
        the JPEGs of `cameras` (default: all, each dataset must have them) and the instruction.
        max_state_dim, max_action_dim: pad to these (0: the mixture's largest), e.g. to keep a pretrained
        model's state and action heads for a finetuning mixture.
        pixels: (size, keypoints) for a frame encoder trained with the head (`embedded` or `live`): the layout
        cameras' frames enter the batch as `pixels` instead of their frozen tokens entering the condition;
        shift: its random-shift augmentation in pixels (0: none).
        trim_end: the actions of each episode's last `trim_end` control steps leave every chunk's target (masked,
        as the padding past an episode's end is); their samples still train the world model. What a recorder logs
        after the task is done (DustBench: 3 steps after success, the arm already leaving) is behaviour from states
        that look like the last ones before it, which an evaluation that stops at success never asks for.
        """
        if condition not in CONDITIONS:
            raise LoaderError(f"condition must be one of {', '.join(CONDITIONS)}, got {condition!r}")
        if condition == "live" and not vision:
            raise LoaderError("condition='live' needs vision=SPEC (tiny, siglip:DIR or dinov2:DIR)")
        if condition == "vlm_live" and not vlm:
            raise LoaderError("condition='vlm_live' needs vlm=DIR (a local vision-language model folder)")
        if not entries:
            raise LoaderError("a mixture needs at least one entry {'path': ..., 'weight': ...}")
        if pixels is not None and condition not in ("embedded", "live"):
            raise LoaderError(f"a learned frame encoder reads the frames: condition must be embedded or live, "
                              f"got {condition!r}")
        if shift < 0 or (shift and pixels is None):
            raise LoaderError(f"frame_shift={shift}: a shift >= 0, and only with a learned frame encoder")
        if isinstance(trim_end, bool) or not isinstance(trim_end, int) or trim_end < 0:
            raise LoaderError(f"action_trim_end={trim_end!r}: a whole number of control steps >= 0 (0: none)")
        sources = [_source(i, e, condition) for i, e in enumerate(entries)]
        datasets = [d for s in sources for d in s.datasets]
        k = _one_k(datasets, k)
        if condition != "live":
            embedder = _one_embedder(datasets)
            d_v, d_t = int(embedder["dim"]), int(embedder["text"]["dim"])
        else:
            from dustdata.embed import load_text, load_vision

            tower = load_vision(vision)
            embedder = {"name": tower.name, **tower.provenance(), "text": load_text().provenance()}
            d_v, d_t = tower.dim, embedder["text"]["dim"]
        embodiments = _embodiments(datasets)
        dims = []
        for which, given in (("state", max_state_dim), ("action", max_action_dim)):
            name, largest = max(((n, len(e.dim_names(which))) for n, e in embodiments.items()), key=lambda x: x[1])
            if given and given < largest:
                raise LoaderError(f"max_{which}_dim={given} is smaller than the {which} of {name} ({largest} dims)")
            dims.append(max(given, largest))
        if condition in VLM_CONDITIONS:
            record, layout = _vlm_layout(datasets, condition, cameras, d_v, d_t, vision_grid, max_text_tokens, vlm,
                                         vlm_layer, trust_remote_code)
            normalizer = _normalizer(datasets, embodiments, action_frame, action_norm)
            return cls(sources, k, *dims, layout, normalizer, condition, vision, embedder, record,
                       trim_end=trim_end, action_norm=action_norm)
        have = list(dict.fromkeys(c for d in datasets for c in d.cameras))
        scene = None
        if condition == "privileged":   # the scene tokens are the whole condition: no camera enters it
            shapes = {(d.privileged["tokens"], d.privileged["dim"]) for d in datasets}
            if len(shapes) > 1:
                raise LoaderError(f"the mixture's privileged scene tokens differ in shape: {sorted(shapes)}")
            scene, have, cameras = shapes.pop(), [], []
        missing = [c for c in cameras or [] if c not in have]
        if cameras and len(missing) == len(cameras):
            raise LoaderError(f"cameras {', '.join(cameras)}: none is in the mixture's datasets (they have {', '.join(have)})")
        for cam in missing:
            # a layout shared with another stage (video pretraining has one camera, the robots two): padding here
            log.warning("camera %r is in none of the mixture's datasets (they have %s): its condition tokens are padding",
                        cam, ", ".join(have))
        try:
            layout = ConditionLayout(tuple(cameras or have), d_v, d_t, int(vision_grid), int(max_text_tokens), scene,
                                     pixels=None if pixels is None else tuple(pixels))
        except ValueError as exc:
            raise LoaderError(str(exc)) from None
        normalizer = _normalizer(datasets, embodiments, action_frame, action_norm)
        return cls(sources, k, *dims, layout, normalizer, condition, vision, embedder, shift=int(shift),
                   trim_end=trim_end, action_norm=action_norm)

    @property
    def samples(self) -> int:
        return sum(n for s in self.sources for _, _, n in s.shard_sizes())

    def info(self) -> dict:
        """What the trainer builds the model and the inference Policy from."""
        lay = self.layout
        return {"d_s": self.state_dim, "d_a": self.action_dim, "k": self.k, "N_v": lay.vision_tokens,
                "D_v": lay.vision_dim, "D_t": lay.text_dim, "D_c": lay.dim, "N_c": lay.tokens,
                "cameras": list(lay.cameras), "samples": self.samples, "condition": self.condition,
                "pixels": lay.pixels,
                "embedder": self.embedder, "vlm": self.vlm,
                "embodiments": {n: {"id": e["id"], "state_dim": len(e["state"]["offset"]),
                                    "action_dim": len(e["action"]["offset"])}
                                for n, e in self.normalizer.embodiments.items()},
                "layout": lay, "normalizer": self.normalizer}

    @property
    def fingerprint(self) -> str:
        """Identifies the stream's inputs: shard contents, weights, k, layout, condition and embedder."""
        desc = {"sources": [_source_key(s) for s in self.sources], "k": self.k,
                "dims": [self.state_dim, self.action_dim], "layout": self.layout.to_dict(), "condition": self.condition,
                "embedder": _embedder_key(self.embedder)}
        if any(self.normalizer.relative(n) for n in self.normalizer.embodiments
               if self.normalizer.embodiments[n].get("action")):
            desc["action_frame"] = "relative"   # only then, as for the VLM below
        if self.action_norm != "spec":   # only then, so that the fingerprints of the schema's modes stay what they were
            desc["action_norm"] = self.action_norm
        if self.shift:
            desc["frame_shift"] = self.shift
        if self.trim_end:
            desc["trim_end"] = self.trim_end
        if self.vlm is not None:   # only then: the fingerprints of runs without a VLM stay what they were
            from dustdata.embed.vlm import match_key

            desc["vlm"] = match_key(self.vlm)
        return hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()


def _source_key(s: _Source) -> list:
    """A source in the mixture's fingerprint: only one drawing episode starts has a third element (its starts), and
    only one without actions a fourth (False), so the fingerprints of other mixtures stay what they were."""
    key = [[d.sha256 for d in s.datasets], s.weight]
    if s.starts or not s.actions:
        key.append(s.starts)
    if not s.actions:
        key.append(False)
    if s.decisions:
        key.append({"decisions": s.decisions})
    return key


def _source(i: int, entry: dict, condition: str) -> _Source:
    if not isinstance(entry, dict) or "path" not in entry or set(entry) - ENTRY_KEYS:
        raise LoaderError(f"mixture entry {i}: expected keys {sorted(ENTRY_KEYS)} with 'path', got {entry!r}")
    paths = entry["path"] if isinstance(entry["path"], (list, tuple)) else [entry["path"]]
    weight = float(entry.get("weight", 1.0))
    if not math.isfinite(weight) or weight <= 0:
        raise LoaderError(f"mixture entry {i} ({paths[0]}): weight must be a positive number, got {weight}")
    if entry.get("shards") is not None and len(paths) != 1:
        raise LoaderError(f"mixture entry {i}: 'shards' lists one dataset's shard URLs; give one path")
    starts = entry.get("starts", 0)
    if isinstance(starts, bool) or not isinstance(starts, int) or starts < 0:
        raise LoaderError(f"mixture entry {i} ({paths[0]}): starts must be a whole number of control steps >= 0 "
                          f"(0: every sample), got {starts!r}")
    decisions = entry.get("decisions", 0)
    if isinstance(decisions, bool) or not isinstance(decisions, int) or decisions < 0:
        raise LoaderError(f"mixture entry {i} ({paths[0]}): decisions must be a whole number of control steps >= 0 "
                          f"(0: every sample), got {decisions!r}")
    if decisions and starts:
        raise LoaderError(f"mixture entry {i} ({paths[0]}): give starts or decisions, not both (decisions draws each "
                          f"episode's start too)")
    if decisions and entry.get("shards") is not None:
        raise LoaderError(f"mixture entry {i} ({paths[0]}): decisions reads the local shards' actions at set-up; "
                          f"it does not take 'shards' URLs")
    actions = entry.get("actions", True)
    if not isinstance(actions, bool):
        raise LoaderError(f"mixture entry {i} ({paths[0]}): actions must be true or false, got {actions!r}")
    datasets = [_open(Path(p), entry.get("shards"), condition) for p in paths]
    if entry.get("subset") is not None:
        datasets = [_subset(i, datasets, entry["subset"])]
    source = _Source(datasets, weight, starts, actions, decisions,
                     _decision_keys(i, datasets, decisions) if decisions else None)
    if decisions and not sum(n for _, _, n in source.shard_sizes()):
        raise LoaderError(f"mixture entry {i} ({paths[0]}): decisions={decisions} draws the steps after each "
                          f"decision point, and its shards hold no samples with actions")
    if starts and not sum(n for _, _, n in source.shard_sizes()):
        raise LoaderError(f"mixture entry {i} ({paths[0]}): starts={starts} draws episode starts, and its manifests "
                          f"list no episodes")
    return source


def _decision_keys(i: int, datasets: list[_Dataset], n: int) -> dict[str, frozenset]:
    """Shard URL -> the keys of its samples fewer than n control steps after a decision point (a `decisions` entry)."""
    from pipelines.keyframes import binary_commands, shard_decision_steps

    out = {}
    for d in datasets:
        binary = binary_commands(d.embodiments)
        for url in d.urls:
            try:
                since, _, _ = shard_decision_steps(url, binary)
            except (DatasetError, KeyError, ValueError) as exc:   # skipped, as the reader skips a corrupt shard
                log.warning("mixture entry %d (%s): shard skipped, its actions cannot be read (%s)", i, url, exc)
                since = {}
            out[url] = frozenset(k for k, s in since.items() if s < n)
    return out


def _subset(i: int, datasets: list[_Dataset], subset) -> _Dataset:
    """One dataset with only the shards at the manifest indices `subset` (a mixture entry's "subset")."""
    if len(datasets) != 1:
        raise LoaderError(f"mixture entry {i}: 'subset' lists one dataset's shard indices; give one path")
    d = datasets[0]
    n = len(d.samples)
    if (not isinstance(subset, (list, tuple)) or not subset
            or any(isinstance(j, bool) or not isinstance(j, int) for j in subset)):
        raise LoaderError(f"mixture entry {i} ({d.root}): subset must be a non-empty list of shard indices, "
                          f"got {subset!r}")
    bad = [j for j in subset if not 0 <= j < n]
    if bad:
        raise LoaderError(f"mixture entry {i} ({d.root}): subset index {bad[0]} is out of range: the manifest lists "
                          f"{n} shards (0..{n - 1})")
    if len(set(subset)) != len(subset):
        raise LoaderError(f"mixture entry {i} ({d.root}): subset lists a shard twice")
    keep = sorted(subset)
    return replace(d, urls=[d.urls[j] for j in keep], samples=[d.samples[j] for j in keep],
                   sha256=[d.sha256[j] for j in keep], episodes=[d.episodes[j] for j in keep])


def _open(root: Path, shards: list[str] | None, condition: str) -> _Dataset:
    try:
        ds = Dataset(root)
    except DatasetError as exc:
        raise LoaderError(str(exc)) from None
    m = ds.manifest
    if condition != "live" and m["embedder"] is None:
        raise LoaderError(f"{root}: has no embeddings; run `dustdata embed {root}` first (or use condition='live')")
    if condition == "vlm" and not m.get("condition"):
        raise LoaderError(f"{root}: has no precomputed VLM condition (`.cond.npy`); run `dustdata embed {root} "
                          f"-o OUT --condition vlm:DIR` first (or use condition='vlm_live' with vlm=DIR)")
    if condition == "privileged" and not m.get("privileged"):
        raise LoaderError(f"{root}: has no privileged scene state (`.privileged.npy`); DustBench recordings get it "
                          f"with `python -m dustdata.sim.dustbench privileged {root} -o OUT`")
    if shards is not None and len(shards) != len(m["shards"]):
        raise LoaderError(f"{root}: {len(shards)} shard URLs given, the manifest lists {len(m['shards'])} shards")
    if condition != "live":
        cameras, target = list(m["embedder"]["cameras"]), m["embedder"]["target_camera"]
    else:
        from dustdata.embed.run import target_camera

        cameras = ds.cameras
        target = target_camera(m, cameras)
    return _Dataset(root=str(root), urls=list(shards) if shards is not None else [str(p) for p in ds.shard_paths],
                    samples=[s["samples"] for s in m["shards"]], sha256=[s["sha256"] for s in m["shards"]],
                    k=m["k"], cameras=cameras, target=target, embodiments=m["embodiments"], embedder=m["embedder"],
                    stats=str(root / m["stats"]["path"]) if m["stats"] else None, privileged=m.get("privileged"),
                    condition=m.get("condition"), all_cameras=list(ds.cameras),
                    episodes=[int(s.get("episodes", 0)) for s in m["shards"]])


def _one_k(datasets: list[_Dataset], k: int | None) -> int:
    want = datasets[0].k if k is None else int(k)
    for d in datasets:
        if d.k != want:
            other = f"the mixture asks for k={want}" if k is not None else f"{datasets[0].root} has k={want}"
            raise LoaderError(f"{d.root}: chunk length k={d.k}, but {other}; a mixture needs one k "
                              f"(convert with the same --k)")
    return want


def _embedder_key(e: dict) -> tuple:
    return tuple(e.get(k) for k in VISION_KEYS), e["text"].get("weights_sha256")


def _describe(e: dict) -> str:
    return f"{e.get('name')} ({e.get('model')}, weights {str(e.get('weights_sha256'))[:12]}, dim {e.get('dim')})"


def _one_embedder(datasets: list[_Dataset]) -> dict:
    """The provenance all datasets share (less each one's instruction table), or a refusal."""
    first = datasets[0]
    for d in datasets:
        if _embedder_key(d.embedder) != _embedder_key(first.embedder):
            raise LoaderError(f"{d.root}: embedded with {_describe(d.embedder)}, but {first.root} with "
                              f"{_describe(first.embedder)}; a mixture needs one embedder (run `dustdata embed` "
                              f"on both with the same --embedder)")
    return {k: v for k, v in first.embedder.items() if k != "instructions"}


def _vlm_layout(datasets: list[_Dataset], condition: str, cameras: list[str] | None, d_v: int, d_t: int, grid: int,
                max_text_tokens: int, vlm: str | None, layer: int | None, trust_remote_code: bool
                ) -> tuple[dict, ConditionLayout]:
    """The VLM condition's provenance (with `tokens`, the mixture's longest prompt) and its layout."""
    from dustdata.embed import EmbedError
    from dustdata.embed.vlm import load_vlm, match_key, max_tokens

    if condition == "vlm":
        first = datasets[0]
        for d in datasets:
            if match_key(d.condition) != match_key(first.condition):
                diff = sorted(k for k in match_key(first.condition) if d.condition.get(k) != first.condition.get(k))
                raise LoaderError(f"{d.root}: its VLM condition differs from {first.root}'s ({', '.join(diff)}); a "
                                  f"mixture needs one (embed both with the same --condition, --layer and --cameras)")
        record = dict(first.condition, tokens=max(int(d.condition["tokens"]) for d in datasets))
        if cameras and list(cameras) != list(record["cameras"]):
            raise LoaderError(f"cameras {', '.join(cameras)}: the precomputed VLM condition holds the frames of "
                              f"{', '.join(record['cameras'])}, in that order; leave cameras empty or name those")
        if vlm:
            log.warning("vlm=%s is not used with condition='vlm': the tokens are read from the datasets", vlm)
    else:
        try:
            model = load_vlm(vlm, layer=layer or None, trust_remote_code=trust_remote_code)
        except EmbedError as exc:
            raise LoaderError(str(exc)) from None
        cams = list(cameras) if cameras else list(dict.fromkeys(c for d in datasets for c in d.all_cameras))
        record = {**model.provenance(), "cameras": cams, "tokens": 0}
        for d in datasets:
            missing = [c for c in cams if c not in d.all_cameras]
            if missing:
                raise LoaderError(f"{d.root}: has no camera {missing[0]!r}; every dataset of a vlm_live mixture needs "
                                  f"all the condition cameras ({', '.join(cams)}), or set cameras")
            record["tokens"] = max(record["tokens"], max_tokens(model, d.root, cams))
    try:
        layout = ConditionLayout(tuple(record["cameras"]), d_v, d_t, int(grid), int(max_text_tokens),
                                 vlm=(record["tokens"], record["dim"]))
    except ValueError as exc:
        raise LoaderError(str(exc)) from None
    return json.loads(json.dumps(record)), layout


def _embodiments(datasets: list[_Dataset]) -> dict[str, Embodiment]:
    """Every embodiment of the mixture; one spec per name and one name per id."""
    seen: dict[str, tuple[str, dict]] = {}
    ids: dict[int, str] = {}
    for d in datasets:
        for name, spec in d.embodiments.items():
            if seen.setdefault(name, (d.root, spec))[1] != spec:
                raise LoaderError(f"{d.root}: embodiment {name} differs from the one in {seen[name][0]}")
            if ids.setdefault(spec["id"], name) != name:
                raise LoaderError(f"{d.root}: embodiment id {spec['id']} is {name} here, {ids[spec['id']]} elsewhere")
    return {name: Embodiment(spec) for name, (_, spec) in seen.items()}


def _normalizer(datasets: list[_Dataset], embodiments: dict[str, Embodiment], action_frame: str = "absolute",
                action_norm: str = "spec") -> Normalizer:
    """From each dataset's stats.json, joined per embodiment over the datasets that hold it."""
    found: dict[str, list[dict]] = {}
    for d in datasets:
        needs = [n for n in d.embodiments if embodiments[n].state_dim + embodiments[n].action_dim]
        if not needs:
            continue  # video only: nothing to normalize
        if d.stats is None or not Path(d.stats).is_file():
            raise LoaderError(f"{d.root}: no stats.json to normalize state and action; run `dustdata stats {d.root}` "
                              f"first")
        stats = json.loads(Path(d.stats).read_text())["embodiments"]
        for name in needs:
            entry = stats.get(name, {})
            for which in ("state", "action"):
                dims = len(embodiments[name].dim_names(which))
                if dims and len(entry.get(which, {}).get("mean", [])) != dims:
                    raise LoaderError(f"{d.stats}: no {which} statistics of {dims} dims for embodiment {name}; "
                                      f"re-run `dustdata stats {d.root}`")
            found.setdefault(name, []).append(entry)
    joined = {n: {w: combine([e[w] for e in entries]) for w in ("state", "action") if embodiments[n].dim_names(w)}
              for n, entries in found.items()}
    if action_frame == "relative":
        for n, entries in found.items():
            if any("action_relative" not in e for e in entries) and embodiments[n].dim_names("action"):
                where = next(d.root for d in datasets if n in d.embodiments)
                raise LoaderError(f"{where}: its stats.json has no relative action statistics (action_frame = "
                                  f"'relative'); re-run `dustdata stats {where}`")
        for n, entries in found.items():
            if embodiments[n].dim_names("action"):
                joined[n]["action_relative"] = combine([e["action_relative"] for e in entries])
    try:
        return Normalizer.from_stats(embodiments, {n: joined.get(n, {}) for n in embodiments}, action_frame,
                                     action_norm)
    except ValueError as exc:
        raise LoaderError(str(exc)) from None


# -- reading: shards -> parts (decoded, paired, normalized) -------------------------------------------


class _Corrupt(Exception):
    pass


@dataclass
class _Part:
    """One shard's samples, decoded, paired and normalized; row i is the shard's i-th sample."""
    keys: list[str]
    frames: dict[str, np.ndarray]  # layout camera -> [n, N_v, D_v]
    target: np.ndarray             # [n, N_v, D_v] target camera
    future: np.ndarray             # [n] row of sample t+k (clamped to the episode's last)
    state: np.ndarray              # [n, d_s] normalized, padded
    state_mask: np.ndarray
    action: np.ndarray             # [n, k, d_a]
    action_mask: np.ndarray
    text: np.ndarray               # [u, M, D_t] instruction token states
    text_mask: np.ndarray          # [u, M]
    text_row: np.ndarray           # [n] row of `text`
    embodiment: np.ndarray         # [n] ids
    scene: np.ndarray | None = None  # [n, N_c, D_c] privileged scene tokens (condition "privileged")
    cond: list | None = None         # n x float16 [n_i, D_c] VLM token states, real tokens only (vlm, vlm_live)
    pixels: dict | None = None       # layout camera -> uint8 [n, S, S, 3] (a learned frame encoder)
    t: np.ndarray | None = None      # [n] control step of each sample in its episode


def _member(raw: dict, name: str, fn=None):
    if name not in raw:
        raise _Corrupt(f"key {raw['__key__']}: member {name} missing")
    try:
        return fn(raw[name]) if fn else raw[name]
    except Exception as exc:  # noqa: BLE001 - any decoder failure is the member's fault
        raise _Corrupt(f"key {raw['__key__']}: member {name}: {exc}") from None


def _float32(a: np.ndarray) -> np.ndarray:
    # torch casts float16 to float32 several times faster than numpy (vectorized).
    return torch.from_numpy(np.ascontiguousarray(a)).float().numpy()


def _fit(tokens: np.ndarray, mask: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Token states [n, L, D] and mask [n, L] cut or zero-padded to m tokens, as float32."""
    out = np.zeros((len(tokens), m, tokens.shape[2]), np.float32)
    out_mask = np.zeros((len(tokens), m), bool)
    n = min(m, tokens.shape[1])
    out[:, :n], out_mask[:, :n] = tokens[:, :n], mask[:, :n]
    return out, out_mask


def _scan_raws(path: str, wanted: set[str]) -> list[dict]:
    """A local shard's samples as webdataset's tar stream groups them ({"__key__": key, suffix: bytes}, the
    members named in `wanted` only), read with dustdata's ustar scanner: webdataset's stream parses every header
    with Python's tarfile, which was ~70% of a loader worker's time per sample (bench/diagnosis_notes.md note 80);
    the scanner reads the fixed header fields directly and seeks past the members it is not asked for."""
    try:
        return [{"__key__": key, **members}
                for key, members in read_samples(Path(path), lambda key, suffix: suffix in wanted)]
    except DatasetError as exc:
        raise _Corrupt(str(exc)) from None


class _Reader:
    """Per process: reads shards into parts, with what it keeps between shards (tables, towers)."""

    def __init__(self, spec: MixtureSpec, corrupt):
        self.spec, self.corrupt = spec, corrupt
        self._datasets: dict[str, Dataset] = {}
        self._tables: dict[str, tuple] = {}
        self._towers = None
        self._vlm = None

    def part(self, d: _Dataset, i: int) -> _Part | None:
        """Shard i of d as a part, or None (counted and logged) if it is corrupt."""
        try:
            return self._read(d, i)
        except _Corrupt as exc:
            with self.corrupt.get_lock():
                self.corrupt.value += 1
                n = self.corrupt.value
            log.warning("%s: shard skipped (%s); %d shard reads failed so far", d.urls[i], exc, n)
            return None

    def _read(self, d: _Dataset, i: int) -> _Part:
        spec, live = self.spec, self.spec.condition == "live"
        vlm = spec.layout.vlm is not None   # the condition is the VLM's: only the target camera's frame tokens
        pixels = spec.layout.pixels
        cams = [] if vlm else [c for c in spec.layout.cameras if c in d.cameras]
        suffix = ".jpg" if live else ".emb.npy"
        wanted = {"meta.json", "state.npy", "action.npy", "action_mask.npy", "instruction.txt",
                  *(f"{c}{suffix}" for c in ({d.target} if pixels else {*cams, d.target}))}
        if pixels:
            wanted |= {f"{c}.jpg" for c in cams}
        if spec.layout.scene is not None:
            wanted.add(SCENE_MEMBER)
        if spec.condition == "vlm":
            wanted.add(COND_MEMBER)
        elif spec.condition == "vlm_live":
            wanted |= {f"{c}.jpg" for c in spec.layout.cameras}
        url = d.urls[i]
        if "://" not in url and not url.startswith("pipe:") and os.path.isfile(url):
            raws = _scan_raws(url, wanted)
        else:   # a URL or a pipe: webdataset's own tar stream
            if d.root not in self._datasets:
                self._datasets[d.root] = Dataset(d.root)
            policy = ErrorPolicy("warn")
            raws = [{m: v for m, v in raw.items() if m in wanted or m == "__key__"}
                    for raw in self._datasets[d.root].pipeline(decode=False, shards=[url], split_by_node=False,
                                                               split_by_worker=False, on_error=policy)]
            if policy.count:
                raise _Corrupt(policy.errors[0])
        if len(raws) != d.samples[i]:
            raise _Corrupt(f"{len(raws)} samples, the manifest says {d.samples[i]}")
        metas = [_member(r, "meta.json", json.loads) for r in raws]
        future = self._pairs(raws, metas)

        def tokens(cam: str) -> np.ndarray:
            if live:
                frames = [_member(r, f"{cam}.jpg", decode_jpeg) for r in raws]
                if len({f.shape for f in frames}) > 1:
                    raise _Corrupt(f"camera {cam}: frames of different sizes")
                out = self._tower()[0].pooled(np.stack(frames))
            else:
                out = [_member(r, f"{cam}.emb.npy", decode_npy) for r in raws]
                if len({a.shape for a in out}) > 1:
                    raise _Corrupt(f"camera {cam}: embeddings of different shapes")
                out = np.stack(out)
            if out.shape[1:] != (EMBEDDED_GRID ** 2, spec.layout.vision_dim):
                raise _Corrupt(f"camera {cam}: tokens of shape {list(out.shape[1:])}, expected "
                               f"[{EMBEDDED_GRID ** 2}, {spec.layout.vision_dim}]")
            return pool_grid(_float32(out), spec.layout.grid)

        frames = {c: tokens(c) for c in dict.fromkeys([*([] if pixels else cams), d.target])}
        images = None
        if pixels:
            images = {}
            for cam in cams:
                got = [frame_pixels(_member(r, f"{cam}.jpg", decode_jpeg), pixels[0]) for r in raws]
                images[cam] = np.stack(got) if got else np.zeros((0, pixels[0], pixels[0], 3), np.uint8)
        if vlm:
            m, n = spec.layout.max_text_tokens, len(raws)
            text, text_mask, text_row = (np.zeros((1, m, spec.layout.text_dim), np.float32), np.zeros((1, m), bool),
                                         np.zeros(n, np.int64))
        else:
            text, text_mask, text_row = self._text(d, raws)
        cond = self._vlm_cond(raws) if vlm else None
        scene = None
        if spec.layout.scene is not None:
            scene = np.stack([_member(r, SCENE_MEMBER, decode_npy) for r in raws])
            if scene.shape[1:] != spec.layout.scene:
                raise _Corrupt(f"member {SCENE_MEMBER} of shape {list(scene.shape[1:])}, expected "
                               f"{list(spec.layout.scene)}")
            scene = _float32(scene)
        return _Part(keys=[r["__key__"] for r in raws], frames={} if pixels else {c: frames[c] for c in cams},
                     target=frames[d.target], future=future, text=text, text_mask=text_mask, text_row=text_row,
                     scene=scene, cond=cond, pixels=images, t=np.array([m["t"] for m in metas], np.int64),
                     **self._robot(d, raws, metas))

    def _vlm_cond(self, raws: list[dict]) -> list[np.ndarray]:
        """Each sample's VLM token states, float16 [n_i, D]: read (vlm) or run on its frames (vlm_live)."""
        lay = self.spec.layout
        if self.spec.condition == "vlm":
            out = [_member(r, COND_MEMBER, decode_npy) for r in raws]
            for r, t in zip(raws, out):
                if t.dtype != np.float16 or t.ndim != 2 or t.shape[1] != lay.dim or not 1 <= len(t) <= lay.tokens:
                    raise _Corrupt(f"key {r['__key__']}: member {COND_MEMBER} is {t.dtype} {list(t.shape)}, expected "
                                   f"float16 [1..{lay.tokens}, {lay.dim}]")
            return out
        if self._vlm is None:
            from dustdata.embed.vlm import load_vlm

            v = self.spec.vlm
            self._vlm = load_vlm(v["model"], layer=v["layer"], trust_remote_code=v.get("trust_remote_code", False))
            if self._vlm.weights_sha256 != v["weights_sha256"]:
                raise LoaderError(f"vlm:{v['model']}: its weights changed since the mixture was set up")
        obs = [([_member(r, f"{c}.jpg", decode_jpeg) for c in lay.cameras], _member(r, "instruction.txt", bytes.decode))
               for r in raws]
        got = self._vlm.embed(obs)
        return [t[:n] for t, n in zip(got["tokens"], got["mask"].sum(1))]

    def _pairs(self, raws: list[dict], metas: list[dict]) -> np.ndarray:
        """Row of sample t+k for each row, after checking every episode is whole and in t order."""
        try:
            ep = np.array([m["episode"] for m in metas], object)
            t = np.array([m["t"] for m in metas], np.int64)
            length = np.array([m["episode_length"] for m in metas], np.int64)
        except (KeyError, TypeError) as exc:
            raise _Corrupt(f"meta.json without {exc}") from None
        first = np.r_[True, ep[1:] != ep[:-1]]
        last = np.r_[first[1:], True]
        start = np.arange(len(t)) - t
        ok = np.where(first, t == 0, np.r_[0, t[:-1]] + 1 == t) & (~last | (t == length - 1))
        ok &= length == length[np.clip(start, 0, len(t) - 1)]
        if not ok.all():
            bad = int(np.flatnonzero(~ok)[0])
            raise _Corrupt(f"key {raws[bad]['__key__']}: episode {ep[bad]} is not whole and in order in this shard")
        return start + np.minimum(t + self.spec.k, length - 1)

    def _robot(self, d: _Dataset, raws: list[dict], metas: list[dict]) -> dict:
        """State and action, normalized per embodiment and padded to the mixture's dims, with masks."""
        n, k, d_s, d_a = len(raws), self.spec.k, self.spec.state_dim, self.spec.action_dim
        out = {"state": np.zeros((n, d_s), np.float32), "state_mask": np.zeros((n, d_s), bool),
               "action": np.zeros((n, k, d_a), np.float32), "action_mask": np.zeros((n, k, d_a), bool),
               "embodiment": np.zeros(n, np.int64)}
        names = [m.get("embodiment") for m in metas]
        for name in dict.fromkeys(names):
            rows = [r for r, x in enumerate(names) if x == name]
            if name not in d.embodiments:
                raise _Corrupt(f"key {raws[rows[0]]['__key__']}: embodiment {name!r} is not in the manifest")
            emb = Embodiment(d.embodiments[name])
            state = [_member(raws[r], "state.npy", decode_npy) for r in rows]
            if any(s.shape != (emb.state_dim,) for s in state):
                raise _Corrupt(f"key {raws[rows[0]]['__key__']}: state is not [{emb.state_dim}] as {name} says")
            action = None
            if emb.has_action:
                action = [_member(raws[r], "action.npy", decode_npy) for r in rows]
                mask = [_member(raws[r], "action_mask.npy", decode_npy) for r in rows]
                if any(a.shape != (k, emb.action_dim) for a in action) or any(m.shape != (k,) for m in mask):
                    raise _Corrupt(f"key {raws[rows[0]]['__key__']}: action is not [{k}, {emb.action_dim}] "
                                   f"with a mask [{k}] as {name} and k say")
                action = np.stack(action)
                mask = np.stack(mask).astype(bool)
                if self.spec.trim_end:   # no action target inside an episode's last trim_end control steps
                    t = np.array([metas[r]["t"] for r in rows], np.int64)[:, None] + np.arange(k)
                    end = np.array([metas[r]["episode_length"] for r in rows], np.int64)[:, None] - self.spec.trim_end
                    mask &= t < end
                out["action_mask"][rows, :, :emb.action_dim] = mask[:, :, None]
            state, action = self.spec.normalizer.normalize(name, np.stack(state).reshape(len(rows), -1), action)
            out["state"][rows, :emb.state_dim] = state
            out["state_mask"][rows, :emb.state_dim] = True
            if action is not None:
                out["action"][rows, :, :emb.action_dim] = action
            out["embodiment"][rows] = emb.id
        return out

    def _text(self, d: _Dataset, raws: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        texts = [_member(r, "instruction.txt", bytes.decode) for r in raws]
        m = self.spec.layout.max_text_tokens
        if self.spec.condition == "live":
            unique = list(dict.fromkeys(texts))
            got = self._tower()[1].embed(unique)
            tokens, mask = _fit(got["tokens"], got["mask"], m)
            return tokens, mask, np.array([unique.index(t) for t in texts], np.int64)
        if d.root not in self._tables:
            from safetensors.numpy import load_file

            table_file, index_file = d.instructions
            table = load_file(Path(d.root) / table_file)
            index = json.loads((Path(d.root) / index_file).read_text())
            self._tables[d.root] = (*_fit(table["tokens"], table["mask"], m), index)
        tokens, mask, index = self._tables[d.root]
        missing = next((t for t in texts if t not in index), None)
        if missing is not None:
            raise _Corrupt(f"instruction {missing!r} is not in {d.instructions[1]}")
        return tokens, mask, np.array([index[t] for t in texts], np.int64)

    def _tower(self):
        if self._towers is None:
            from dustdata.embed import load_text, load_vision

            self._towers = (load_vision(self.spec.vision), load_text())
        return self._towers


# -- the stream: blocks, mixing, batches ---------------------------------------------------------------


@dataclass
class _Block:
    parts: list[_Part]
    part: np.ndarray  # [size] part of each position
    row: np.ndarray   # [size] row in that part


class _SourceStream:
    """One source's samples as one reader sees them, from sample `start` on."""

    def __init__(self, stream: "MixtureStream", reader: _Reader, index: int, slot: int, slots: int, start: int):
        self.stream, self.reader, self.index, self.slot, self.slots = stream, reader, index, slot, slots
        src = stream.spec.sources[index]
        self.shards = src.shard_sizes()
        total = sum(n for _, _, n in self.shards)
        # A small source's block is this reader's share of a pass, not several passes of the same shards.
        self.target = max(1, min(stream.shuffle, -(-total // slots)))
        self._perms: dict[int, np.ndarray] = {}
        self.block = self.q = 0  # block index; its first shard in this reader's sequence
        # Skip whole blocks by their manifest sizes: nothing is read.
        while True:
            _, end, size = self._plan(self.q)
            if start < size:
                break
            start, self.block, self.q = start - size, self.block + 1, end
        self.offset, self.current = start, None

    def _shard(self, q: int) -> tuple[_Dataset, int, int]:
        """The q-th shard of this reader: position slot + q * slots of the passes laid end to end."""
        p, i = divmod(self.slot + q * self.slots, len(self.shards))
        if p not in self._perms:
            self._perms = {p: np.random.default_rng([self.stream.seed, 1, self.index, p]).permutation(len(self.shards))}
        return self.shards[self._perms[p][i]]

    def _plan(self, q: int) -> tuple[list, int, int]:
        """The block starting at shard q: (shards, next block's q, samples)."""
        shards, size = [], 0
        while size < self.target:
            shards.append(self._shard(q))
            size, q = size + shards[-1][2], q + 1
        return shards, q, size

    def _load(self) -> _Block:
        shards, q, size = self._plan(self.q)
        parts, rows, tried = [], [], 0
        src = self.stream.spec.sources[self.index]
        while True:
            for d, i, _ in shards:
                p = self.reader.part(d, i)
                if p is not None:   # the rows this source draws from it (all, the starts, or the decisions')
                    parts.append(p)
                    rows.append(src.rows(d.urls[i], p))
            tried += len(shards)
            if sum(map(len, rows)):
                break
            if tried >= len(self.shards):
                raise LoaderError(f"mixture entry {self.index} ({self.shards[0][0].root}): no shard could be read "
                                  f"that holds a sample the entry draws")
            shards, q, _ = self._plan(q)  # a block that reads nothing takes the next block's shards
        sizes = np.array([len(r) for r in rows])
        perm = np.random.default_rng([self.stream.seed, 2, self.index, self.slot, self.block]).permutation(size)
        g = perm % sizes.sum()
        part = np.searchsorted(np.cumsum(sizes), g, side="right")
        return _Block(parts, part, np.concatenate(rows)[g])   # g indexes the parts' rows laid end to end

    def take(self, n: int) -> list[tuple[_Part, np.ndarray, np.ndarray]]:
        """The next n samples as (part, its rows, their places among the n)."""
        out, done = [], 0
        while done < n:
            if self.current is None:
                self.current = self._load()
            b = self.current
            m = min(n - done, len(b.part) - self.offset)
            part, row = b.part[self.offset:self.offset + m], b.row[self.offset:self.offset + m]
            for p in np.unique(part):
                sel = np.flatnonzero(part == p)
                out.append((b.parts[p], row[sel], done + sel))
            self.offset, done = self.offset + m, done + m
            if self.offset == len(b.part):
                self.current, self.offset = None, 0
                self.block, self.q = self.block + 1, self._plan(self.q)[1]
        return out


class MixtureStream(IterableDataset):
    """Endless batches of one rank (see the module docstring); iterate once, from `start_batch`."""

    def __init__(self, spec: MixtureSpec, batch_size: int, *, seed: int, start_batch: int, rank: int,
                 world_size: int, shuffle: int):
        if batch_size < 1 or start_batch < 0 or shuffle < 1 or not 0 <= rank < world_size:
            raise LoaderError(f"need batch_size >= 1, start_batch >= 0, shuffle >= 1 and 0 <= rank < world_size; "
                              f"got {batch_size}, {start_batch}, {shuffle}, rank {rank} of {world_size}")
        self.spec, self.batch_size, self.seed, self.start_batch = spec, batch_size, seed, start_batch
        self.rank, self.world_size, self.shuffle = rank, world_size, shuffle
        self._corrupt = multiprocessing.Value("q", 0)  # shared with the worker processes

    @property
    def corrupt_shards(self) -> int:
        """Shard reads that failed and were skipped, over all workers."""
        return self._corrupt.value

    def __iter__(self):
        info = get_worker_info()
        workers, worker = (info.num_workers, info.id) if info else (1, 0)
        # The DataLoader takes batch start+i from worker i % workers, so worker w makes the batches
        # b = start + w (mod workers): it plays the reader ("lane") that owns that residue class, and
        # batch b is the same whatever the start.
        first = self.start_batch + worker
        lane = first % workers
        slot, slots = self.rank * workers + lane, self.world_size * workers
        for i, src in enumerate(self.spec.sources):
            n = sum(len(d.samples) for d in src.datasets)
            if n < slots:
                log.warning("mixture entry %d (%s): %d shards for %d readers (ranks x workers): readers share shards "
                            "within a pass; write smaller shards", i, src.datasets[0].root, n, slots)
        weights = np.array([s.weight for s in self.spec.sources], np.float64)
        cdf = np.cumsum(weights) / weights.sum()
        rng = np.random.default_rng([self.seed, 0, slot])
        # Replay the source draws of the batches before ours: they tell where each source's stream is.
        before, counts = (first - lane) // workers * self.batch_size, np.zeros(len(cdf), np.int64)
        for chunk in range(0, before, 1 << 20):
            counts += np.bincount(self._draw(rng, cdf, min(1 << 20, before - chunk)), minlength=len(cdf))
        reader = _Reader(self.spec, self._corrupt)
        streams = [_SourceStream(self, reader, i, slot, slots, int(c)) for i, c in enumerate(counts)]
        index = first
        while True:
            src = self._draw(rng, cdf, self.batch_size)
            picks = []
            for i, stream in enumerate(streams):
                where = np.flatnonzero(src == i)
                if len(where):
                    actions = self.spec.sources[i].actions
                    picks += [(p, rows, where[at], actions) for p, rows, at in stream.take(len(where))]
            # the augmentation's own stream, keyed by the batch index: the source draws above stay replayable
            yield self._collate(picks, np.random.default_rng([self.seed, 1, self.rank, index]))
            index += workers

    @staticmethod
    def _draw(rng: np.random.Generator, cdf: np.ndarray, n: int) -> np.ndarray:
        return np.minimum(np.searchsorted(cdf, rng.random(n), side="right"), len(cdf) - 1)

    def _collate(self, picks: list, rng: np.random.Generator | None = None) -> dict:
        spec, lay, b = self.spec, self.spec.layout, self.batch_size
        n_v, d_v = lay.vision_tokens, lay.vision_dim
        frames = {c: np.zeros((b, n_v, d_v), np.float32) for c in lay.cameras}
        present = {c: np.zeros(b, bool) for c in lay.cameras}
        text = np.zeros((b, lay.max_text_tokens, lay.text_dim), np.float32)
        text_mask = np.zeros((b, lay.max_text_tokens), bool)
        out = {"state": np.zeros((b, spec.state_dim), np.float32), "state_mask": np.zeros((b, spec.state_dim), bool),
               "action": np.zeros((b, spec.k, spec.action_dim), np.float32),
               "action_mask": np.zeros((b, spec.k, spec.action_dim), bool),
               "future": np.zeros((b, n_v, d_v), np.float32), "future_mask": np.zeros(b, bool),
               "embodiment": np.zeros(b, np.int64), "t": np.zeros(b, np.int64)}
        keys = [""] * b
        scene = np.zeros((b, lay.tokens, lay.dim), np.float32) if lay.scene is not None else None
        vlm = [None] * b if lay.vlm is not None else None
        pixels = np.zeros((b, len(lay.cameras), lay.pixels[0], lay.pixels[0], 3), np.uint8) if lay.pixels else None
        for part, rows, where, actions in picks:
            if scene is not None:
                scene[where] = part.scene[rows]
            if vlm is not None:
                for w, r in zip(where, rows):
                    vlm[w] = part.cond[r]
            for cam, tokens in part.frames.items():
                frames[cam][where] = tokens[rows]
                present[cam][where] = True
            for cam, images in (part.pixels or {}).items():
                pixels[where, lay.cameras.index(cam)] = images[rows]
                present[cam][where] = True
            text[where] = part.text[part.text_row[rows]]
            text_mask[where] = part.text_mask[part.text_row[rows]]
            for name in ("state", "state_mask", "action", "action_mask", "embodiment"):
                out[name][where] = getattr(part, name)[rows]
            if not actions:   # the entry's `actions = false`
                out["action"][where], out["action_mask"][where] = 0, False
            out["t"][where] = part.t[rows]   # the control step within its episode
            out["future"][where] = part.target[part.future[rows]]
            out["future_mask"][where] = True
            for w, r in zip(where, rows):
                keys[w] = part.keys[r]
        if scene is not None:
            out["cond"], out["cond_mask"] = scene_condition(scene)
        elif vlm is not None:
            out["cond"], out["cond_mask"] = vlm_condition(vlm, lay)
        else:
            out["cond"], out["cond_mask"] = build_condition(frames, text, text_mask, lay, frame_mask=present)
        if pixels is not None:
            out["pixels"] = shift_frames(pixels, spec.shift, rng) if spec.shift else pixels
        batch = {name: torch.from_numpy(a) for name, a in out.items()}
        batch["keys"] = keys
        return batch


def shift_frames(pixels: np.ndarray, shift: int, rng: np.random.Generator | None) -> np.ndarray:
    """uint8 [..., S, S, 3] -> each frame moved by up to `shift` pixels in x and y: an edge-padded random crop
    (DrQ's augmentation, robomimic's crop randomizer), offsets drawn per frame from rng."""
    rng = rng if rng is not None else np.random.default_rng(0)
    lead, (s, _, c) = pixels.shape[:-3], pixels.shape[-3:]
    flat = pixels.reshape(-1, s, s, c)
    padded = np.pad(flat, ((0, 0), (shift, shift), (shift, shift), (0, 0)), mode="edge")
    dy, dx = rng.integers(0, 2 * shift + 1, (2, len(flat)))
    out = np.stack([padded[i, y:y + s, x:x + s] for i, (y, x) in enumerate(zip(dy, dx))]) if len(flat) else flat
    return out.reshape(*lead, s, s, c)


# -- the loader ----------------------------------------------------------------------------------------


def _rank_world(rank: int | None, world_size: int | None) -> tuple[int, int]:
    """Explicit values, else torch.distributed's, else the RANK / WORLD_SIZE variables torchrun sets."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        r, w = dist.get_rank(), dist.get_world_size()
    else:
        r, w = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    return (r if rank is None else rank), (w if world_size is None else world_size)


def make_loader(spec: MixtureSpec, batch_size: int = 32, *, num_workers: int = 2, seed: int = 0,
                start_batch: int = 0, rank: int | None = None, world_size: int | None = None,
                shuffle: int = DEFAULT_SHUFFLE, prefetch_factor: int = 2, pin_memory: bool | None = None,
                resume: dict | None = None) -> DataLoader:
    """A DataLoader of this rank's endless batches from `start_batch` on (iterate it once).

    The batches depend on (spec, batch_size, seed, shuffle, world_size, num_workers) and the batch
    index only. shuffle: samples per block (whole shards, at least one); each worker holds one block
    per source, its tokens as float32. resume: a `loader_state` dict; its settings replace the
    arguments above. The count of skipped corrupt shards is `loader.dataset.corrupt_shards`.
    """
    rank, world_size = _rank_world(rank, world_size)
    if resume is not None:
        if resume.get("mixture") != spec.fingerprint:
            raise LoaderError("the saved data position is of another mixture (datasets, weights, k or layout differ); "
                              "it cannot resume this one")
        if resume["world_size"] != world_size:
            raise LoaderError(f"the saved data position is of {resume['world_size']} ranks, this run has {world_size}: "
                              f"the shard split would differ")
        batch_size, num_workers, seed = resume["batch_size"], resume["num_workers"], resume["seed"]
        start_batch, shuffle = resume["start_batch"], resume["shuffle"]
    stream = MixtureStream(spec, batch_size, seed=seed, start_batch=start_batch, rank=rank, world_size=world_size,
                           shuffle=shuffle)
    return DataLoader(stream, batch_size=None, num_workers=num_workers,
                      pin_memory=torch.cuda.is_available() if pin_memory is None else pin_memory,
                      prefetch_factor=prefetch_factor if num_workers else None)
    # not persistent_workers: the stream is endless and iterated once, and a persistent loader keeps its
    # workers (and their blocks) alive as long as the loader, which leaked them across trainings in one process


def loader_state(loader: DataLoader, batches_consumed: int) -> dict:
    """The data position after taking `batches_consumed` batches from `loader`: plain JSON for a checkpoint."""
    s: MixtureStream = loader.dataset
    return {"mixture": s.spec.fingerprint, "start_batch": s.start_batch + int(batches_consumed),
            "batch_size": s.batch_size, "seed": s.seed, "shuffle": s.shuffle, "num_workers": loader.num_workers,
            "world_size": s.world_size}
