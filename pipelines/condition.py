"""The condition Phi_t: frozen frame tokens of every camera and the instruction's token states, as one sequence.

Layout of `cond` [..., N_c, D_c], D_c = D_v + D_t + n_sources, n_sources = len(cameras) + 1:

    tokens   [0, N_v)                     camera 0's current frame (grid x grid pooled tokens)
             [N_v, 2 N_v) ...             camera 1, ... in the layout's camera order
             [n_cams N_v, N_c)            the instruction's token states, N_c = n_cams N_v + max_text_tokens
    channels [0, D_v)                     vision tokens (zero on text tokens)
             [D_v, D_v + D_t)             text tokens (zero on vision tokens)
             [D_v + D_t + i]              1 on tokens of source i (camera i, or the text: i = n_cams)

The channel blocks are disjoint, so one Linear over D_c equals a separate projection per source plus a
learned per-source bias. Padding tokens (a camera the sample lacks, text past its length or past
`max_text_tokens`) are all zero, with `cond_mask` False. The training loader and the policy at
inference (frames embedded live, or read from `.emb.npy`) both call `build_condition`.

A `scene` layout (tokens, dim) replaces all of it: the condition is a per-sample
`{key}.privileged.npy` of ground-truth scene tokens (DustBench's object poses and roles,
dustdata/sim/dustbench/privileged.py), its last channel 1 on real tokens: no frames, no text (or, with the
binding tokens, the instruction's named colours as one token whose `instruction` feature is 1).

A `pixels` layout (size, keypoints) keeps the instruction's tokens and the per-source channels but
gives each camera `keypoints` rows whose content the model writes: a keypoint encoder trained with the
head (dust_model/encoders.PixelEncoder) over the camera's frame resized to size x size
(`frame_pixels`, the same for the loader and the policy). Here those rows carry only the camera's
source channel and mask; the frozen tower's tokens still make the world-model target.

A `vlm` layout (tokens, dim) replaces it too: the condition is a frozen vision-language model's token
states over the layout cameras' current frames and the instruction (dustdata/embed/vlm.py), read from
each sample's `{key}.cond.npy` (float16 [n, dim], real tokens only) or run live, zero-padded to `tokens`
with cond_mask False past n. D_c is the VLM's width; `cameras` is the order of the images in the prompt.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

EMBEDDED_GRID = 8  # `dustdata embed` stores 64 = 8x8 pooled tokens per frame
GRIDS = (8, 4)


def pool_grid(tokens: np.ndarray, grid: int) -> np.ndarray:
    """float tokens [..., 64, D] on the 8x8 grid -> float32 [..., grid*grid, D] (exact average of blocks)."""
    if grid not in GRIDS:
        raise ValueError(f"vision_grid must be one of {GRIDS}, got {grid}")
    n, d = tokens.shape[-2:]
    if n == grid * grid:
        return np.asarray(tokens, np.float32)
    if n != EMBEDDED_GRID ** 2:
        raise ValueError(f"expected {EMBEDDED_GRID ** 2} frame tokens (an 8x8 grid), got {n}")
    f = EMBEDDED_GRID // grid
    lead = tokens.shape[:-2]
    blocks = np.asarray(tokens, np.float32).reshape(*lead, grid, f, grid, f, d)
    return blocks.mean(axis=(-4, -2)).reshape(*lead, grid * grid, d)


@dataclass(frozen=True)
class ConditionLayout:
    cameras: tuple[str, ...]
    vision_dim: int
    text_dim: int
    grid: int = EMBEDDED_GRID
    max_text_tokens: int = 16
    scene: tuple[int, int] | None = None   # (tokens, dim) of a privileged scene-state condition
    vlm: tuple[int, int] | None = None     # (tokens, dim) of a VLM token-state condition
    pixels: tuple[int, int] | None = None  # (frame size, keypoints per camera) of a learned frame encoder

    def __post_init__(self):
        if self.pixels is not None:
            if self.scene is not None or self.vlm is not None or len(self.pixels) != 2:
                raise ValueError(f"a learned frame encoder needs (size, keypoints) and frames, got {self.pixels}")
            size, keypoints = (int(v) for v in self.pixels)
            if size < 16 or size % 4 or keypoints < 1:
                raise ValueError(f"frame_size must be a multiple of 4 and >= 16, keypoints >= 1; got {size}, {keypoints}")
            object.__setattr__(self, "pixels", (size, keypoints))
        if self.vlm is not None:
            if self.scene is not None or len(self.vlm) != 2 or min(self.vlm) < 1 or not self.cameras:
                raise ValueError(f"a VLM condition needs (tokens, dim) >= 1, at least one camera and no scene; got "
                                 f"{self.vlm}, cameras {list(self.cameras)}")
            object.__setattr__(self, "vlm", tuple(int(v) for v in self.vlm))
            if self.grid not in GRIDS:   # the world-model target's grid still
                raise ValueError(f"vision_grid must be one of {GRIDS}, got {self.grid}")
            return
        if self.scene is not None:
            if len(self.scene) != 2 or min(self.scene) < 1:
                raise ValueError(f"a scene condition needs (tokens, dim) >= 1, got {self.scene}")
            object.__setattr__(self, "scene", tuple(int(v) for v in self.scene))
            return
        if self.grid not in GRIDS:
            raise ValueError(f"vision_grid must be one of {GRIDS}, got {self.grid}")
        if self.max_text_tokens < 1 or not self.cameras:
            raise ValueError(f"a condition needs at least one camera and one text token, got cameras "
                             f"{list(self.cameras)} and max_text_tokens {self.max_text_tokens}")

    @property
    def vision_tokens(self) -> int:
        """N_v: tokens per frame."""
        return self.grid * self.grid

    @property
    def frame_tokens(self) -> int:
        """Condition rows per camera: the pooled grid, or the learned encoder's keypoints."""
        return self.pixels[1] if self.pixels is not None else self.vision_tokens

    @property
    def tokens(self) -> int:
        """N_c."""
        if self.scene is not None:
            return self.scene[0]
        if self.vlm is not None:
            return self.vlm[0]
        return len(self.cameras) * self.frame_tokens + self.max_text_tokens

    @property
    def dim(self) -> int:
        """D_c."""
        if self.scene is not None:
            return self.scene[1]
        if self.vlm is not None:
            return self.vlm[1]
        return self.vision_dim + self.text_dim + len(self.cameras) + 1

    def to_dict(self) -> dict:
        d = dict(asdict(self), cameras=list(self.cameras))
        if self.pixels is None:   # layouts (and stream fingerprints) from before the learned encoder stay as they were
            del d["pixels"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ConditionLayout":
        return cls(**dict(d, cameras=tuple(d["cameras"]), scene=tuple(d["scene"]) if d.get("scene") else None,
                          vlm=tuple(d["vlm"]) if d.get("vlm") else None,
                          pixels=tuple(d["pixels"]) if d.get("pixels") else None))


def frame_pixels(frames: np.ndarray, size: int) -> np.ndarray:
    """uint8 RGB [..., H, W, 3] -> uint8 [..., size, size, 3] (cv2 INTER_AREA, as the loader and the policy)."""
    import cv2

    frames = np.asarray(frames, np.uint8)
    if frames.shape[-3:-1] == (size, size):
        return frames
    flat = frames.reshape(-1, *frames.shape[-3:])
    out = np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in flat]) if len(flat) else \
        np.zeros((0, size, size, 3), np.uint8)
    return out.reshape(*frames.shape[:-3], size, size, 3)


def instruction_channel(layout: ConditionLayout, scene_features=None) -> int | None:
    """The channel of Phi_t that is 1 on the instruction's tokens, or None where the condition has no tokens of its
    own for the instruction: frames + text (the text source's one-hot, the last channel), a scene whose features
    name an `instruction` token (DustBench's binding tokens), not a VLM's fused sequence nor role-labelled scene
    tokens. What instruction dropout masks in training and classifier-free guidance masks in sampling."""
    if layout.vlm is not None:
        return None
    if layout.scene is not None:
        features = list(scene_features or [])
        return features.index("instruction") if "instruction" in features else None
    return layout.dim - 1


def whitening_blocks(layout: ConditionLayout, scene_features=None) -> list[tuple[int, int]]:
    """The channel blocks [lo, hi) of Phi_t that `arch.cond_whiten` whitens, each a frozen model's features:
    the frame tokens' and the text tokens' channels (only the text's where a learned encoder writes the frame
    rows), a VLM's token states, a scene's `text:*` features (DustBench's text binding tokens); none for
    role- or colour-labelled scene tokens (one-hots, already as separable as they can be)."""
    if layout.vlm is not None:
        return [(0, layout.dim)]
    if layout.scene is not None:
        features = list(scene_features or [])
        text = [i for i, f in enumerate(features) if f.startswith("text:")]
        return [(text[0], text[-1] + 1)] if text else []
    v, t = layout.vision_dim, layout.text_dim
    return ([] if layout.pixels is not None else [(0, v)]) + [(v, v + t)]


def scene_condition(tokens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Privileged scene tokens [..., N, D] (last channel 1 on real tokens) -> (cond float32, cond_mask bool)."""
    tokens = np.asarray(tokens, np.float32)
    return tokens, tokens[..., -1] > 0.5


def vlm_condition(tokens, layout: ConditionLayout) -> tuple[np.ndarray, np.ndarray]:
    """VLM token states: one sample's [n, D] or a list of them (each its real tokens only) -> (cond float32
    [(B,) N_c, D], cond_mask bool [(B,) N_c]), zero-padded to the layout's N_c; past it they are cut."""
    single = isinstance(tokens, np.ndarray) and tokens.ndim == 2
    rows = [tokens] if single else list(tokens)
    n_c, d = layout.vlm
    cond = np.zeros((len(rows), n_c, d), np.float32)
    mask = np.zeros((len(rows), n_c), bool)
    for i, t in enumerate(rows):
        if t.ndim != 2 or t.shape[1] != d:
            raise ValueError(f"VLM tokens of shape {list(t.shape)}, the layout has {d} channels")
        n = min(len(t), n_c)
        cond[i, :n], mask[i, :n] = t[:n], True
    return (cond[0], mask[0]) if single else (cond, mask)


def build_condition(frame_tokens: dict[str, np.ndarray], text_tokens: np.ndarray, text_mask: np.ndarray,
                    layout: ConditionLayout, frame_mask: dict[str, np.ndarray] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """-> (cond float32 [..., N_c, D_c], cond_mask bool [..., N_c]) for one sample or a batch.

    frame_tokens: camera -> [..., 64, D_v] (pooled here to the layout's grid) or already [..., N_v, D_v];
    a layout camera missing from the dict is padding. With a `pixels` layout the values are not read: a camera
    in the dict gets its rows' source channel and mask, the model writes their content. frame_mask: camera -> bool [...], False where a
    sample of the batch lacks that camera. text_tokens [..., L, D_t], text_mask bool [..., L]: the
    first `max_text_tokens` are kept.
    """
    unknown = sorted(set(frame_tokens) - set(layout.cameras))
    if unknown:
        raise ValueError(f"camera {unknown[0]!r} is not in the condition layout {list(layout.cameras)}")
    text_tokens, text_mask = np.asarray(text_tokens), np.asarray(text_mask, bool)
    lead = text_mask.shape[:-1]
    n_v, d_v, d_t = layout.frame_tokens, layout.vision_dim, layout.text_dim
    if text_tokens.shape[-1] != d_t:
        raise ValueError(f"text tokens have {text_tokens.shape[-1]} channels, the layout {d_t}")
    n_cams, onehot = len(layout.cameras), d_v + d_t
    cond = np.zeros((*lead, layout.tokens, layout.dim), np.float32)
    mask = np.zeros((*lead, layout.tokens), bool)
    for i, cam in enumerate(layout.cameras):
        if cam not in frame_tokens:
            continue
        present = np.ones(lead, bool) if frame_mask is None or cam not in frame_mask else frame_mask[cam]
        rows = slice(i * n_v, (i + 1) * n_v)
        if layout.pixels is None:
            tokens = pool_grid(frame_tokens[cam], layout.grid)
            if tokens.shape[-1] != d_v:
                raise ValueError(f"camera {cam!r}: frame tokens have {tokens.shape[-1]} channels, the layout {d_v}")
            np.copyto(cond[..., rows, :d_v], tokens, where=present[..., None, None])  # a bool multiply is ~5x slower
        cond[..., rows, onehot + i] = present[..., None]
        mask[..., rows] = present[..., None]
    m = min(text_mask.shape[-1], layout.max_text_tokens)
    rows = slice(n_cams * n_v, n_cams * n_v + m)
    np.copyto(cond[..., rows, d_v:onehot], text_tokens[..., :m, :], where=text_mask[..., :m, None])
    cond[..., rows, onehot + n_cams] = text_mask[..., :m]
    mask[..., rows] = text_mask[..., :m]
    return cond, mask
