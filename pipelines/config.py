"""Training configs: a TOML file plus `--set key=value` overrides, every key checked.

    stage = "finetune"            # "pretrain" (world-model loss only) or "finetune" (joint loss)
    model = "dust"                # dust | groot_dit | flare | dit_decoupled | mmdit_joint
    preset = "small"              # paper | small | tiny; [arch] overrides single dials
    out = "runs/finetune"
    init_from = "runs/pretrain"   # a run dir (its latest checkpoint) or a ckpt-XXXXXXX dir
    steps = 2000
    [[data]]
    path = "data/robot"
    weight = 1.0

An unknown key is refused with the closest known key; values keep their TOML types.
"""
from __future__ import annotations

import difflib
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from dust_model import MODELS, PRESETS, DustConfig
from pipelines.normalize import ACTION_NORMS

STAGES = ("pretrain", "finetune")
ARCH_KEYS = ("width", "heads", "mmdit_layers", "dit_layers", "ff_mult", "hidden", "cond_layers", "cond_width",
             "cond_whiten", "future_tokens", "num_embodiments", "lambda_wm", "lambda_align", "align_layer", "beta_s",
             "frame_width", "frame_aux", "cond_aux", "cond_aux_starts", "cond_aux_embodiment", "free_cond_grad")


class ConfigError(ValueError):
    """A training config is refused; one line naming the file and key."""


@dataclass
class TrainConfig:
    out: str = "runs/dust"
    stage: str = "finetune"
    model: str = "dust"
    preset: str = "small"
    arch: dict = field(default_factory=dict)       # overrides of the preset's architecture dials
    init_from: str = ""
    data: list = field(default_factory=list)       # [{"path": ..., "weight": ...}, ...]
    # padding of state and action: fixed across stages so a pretrained head loads into a finetune run
    max_state_dim: int = 0                         # 0: the mixture's largest
    max_action_dim: int = 0
    vision_grid: int = 4
    action_frame: str = "absolute"                 # "relative": chunk rows minus the state s_t (paired dims)
    action_norm: str = "spec"                      # the continuous action dims' normalization: "spec" (the
                                                   # embodiment schema's, e.g. min_max), min_max, q99 or mean_std
    action_trim_end: int = 0                       # mask the actions of each episode's last n control steps out of
                                                   # the chunks: a recording's tail after the task is done (0: none)
    max_text_tokens: int = 16
    cameras: list = field(default_factory=list)    # condition cameras; empty: all
    condition: str = "embedded"                    # embedded | live | privileged | vlm | vlm_live
    vision: str = ""                               # live mode: the frozen tower (load_vision spec)
    # the condition's frames: "frozen" (the tower's tokens, the paper's), "learned" (a keypoint conv encoder over
    # the raw frames, trained with the head) or "patches" (ViT's patch embedding of the raw frames, trained with the
    # head); either way the world-model target stays the frozen tower's tokens
    frames: str = "frozen"
    frame_size: int = 64                           # learned, patches: frames resized to this square
    keypoints: int = 16                            # learned: spatial-softmax keypoints per camera
    patch_grid: int = 4                            # patches: cells per side (patch_grid^2 condition rows per camera)
    patch_pool: int = 4                            # patches: each cell area-averaged to this many pixels per side
    frame_shift: int = 4                           # learned, patches: random-shift augmentation in pixels (0: none)
    frame_film: bool = False                       # learned, patches: FiLM the encoder by the instruction (RT-1, BC-Z)
    cond_film: bool = False                        # FiLM every frame token of the condition by the instruction
    cond_query: bool = False                       # the instruction as a query over the condition's frame tokens:
                                                   # what they hold where it points, added to its text tokens
    cond_positions: bool = False                   # give the condition's frame tokens their grid cell's position
    keyframe_weight: float = 0.0                   # weight the action loss by what the state leaves unexplained,
                                                   # to this power (pipelines/keyframes.py; 0: uniform)
    cond_aux_keyframes: float = 0.0                # weight arch.cond_aux's regression of each sample by its keyframe
                                                   # weight to this power (pipelines/keyframes.py; 0: uniform): the
                                                   # decisions wherever in an episode they fall (after a grasp too)
    cond_aux_events: bool = False                  # arch.cond_aux_starts counts its first steps from every change
                                                   # of a binary action command too (a gripper closing or opening:
                                                   # after a grasp, where to carry it), not only from the start
    start_weight: float = 0.0                      # weight the action loss of each episode's first start_steps
                                                   # samples by this, normalized to mean 1 (0: uniform): where the
                                                   # choice is made, before the arm's motion shows it
    start_steps: int = 4
    instruction_dropout: float = 0.0               # drop the instruction's tokens from this fraction of samples,
                                                   # so the policy also learns without it: what classifier-free
                                                   # guidance (`dustdata eval --guidance W`) needs
    state_dropout: float = 0.0                     # drop the state from this fraction of samples (its mask zeroed),
                                                   # so the policy must also act from the frames and the instruction
                                                   # alone: ChauffeurNet's past-motion dropout against copycat
                                                   # policies that carry on the way the arm is already going
    vlm: str = ""                                  # vlm_live: the frozen VLM's local folder (vlm:DIR or DIR)
    vlm_layer: int = 0                             # vlm_live: its LLM layer (1..N, negative from the end; 0: N // 2)
    trust_remote_code: bool = False                # vlm_live: run the VLM folder's own model code
    seed: int = 0
    steps: int = 1000
    batch_size: int = 32
    grad_accum: int = 1
    lr: float = 1e-4
    betas: list = field(default_factory=lambda: [0.95, 0.999])
    eps: float = 1e-8
    weight_decay: float = 1e-5
    warmup: float = 0.05                           # fraction of steps
    grad_clip: float = 1.0
    ema: float = 0.0                               # EMA decay of the weights; 0 = off
    compile: bool = False
    bf16: bool = True                              # autocast on CUDA
    cpu_bf16: bool = False                         # autocast to bfloat16 on the CPU too: for CPUs with bf16
                                                   # instructions (avx512_bf16, amx_bf16) and wide models; on a
                                                   # Zen 5 the bare head's step was 1.17x (width 128) and 1.81x
                                                   # (width 512) faster, demo_joint.toml's 1.12x slower
    num_workers: int = 2
    shuffle: int = 1000
    log_every: int = 10
    ckpt_every: int = 200
    keep: int = 3
    device: str = "auto"

    def __post_init__(self):
        checks = [(self.stage in STAGES, f"stage must be one of {', '.join(STAGES)}, got {self.stage!r}"),
                  (self.model in MODELS, f"model must be one of {', '.join(MODELS)}, got {self.model!r}"),
                  (self.preset in PRESETS, f"preset must be one of {', '.join(PRESETS)}, got {self.preset!r}"),
                  (self.steps >= 1 and self.batch_size >= 1 and self.grad_accum >= 1,
                   "steps, batch_size and grad_accum must be >= 1"),
                  (bool(self.data), "no [[data]] entries: a run needs at least one dataset"),
                  (self.ckpt_every >= 1 and self.keep >= 1 and self.log_every >= 1,
                   "ckpt_every, keep and log_every must be >= 1"),
                  (0 <= self.warmup < 1, f"warmup is a fraction of the steps in [0, 1), got {self.warmup}"),
                  (self.action_frame in ("absolute", "relative"),
                   f"action_frame must be 'absolute' or 'relative', got {self.action_frame!r}"),
                  (self.action_norm in ACTION_NORMS,
                   f"action_norm must be one of {', '.join(ACTION_NORMS)}, got {self.action_norm!r}"),
                  (0 <= self.instruction_dropout < 1,
                   f"instruction_dropout is a fraction of the samples in [0, 1), got {self.instruction_dropout}"),
                  (self.start_weight >= 0 and self.start_steps >= 1,
                   f"start_weight must be >= 0 and start_steps >= 1, got {self.start_weight} and {self.start_steps}"),
                  (self.cond_aux_keyframes >= 0 and (self.cond_aux_keyframes == 0
                                                     or float(self.arch.get("cond_aux", 0)) > 0),
                   f"cond_aux_keyframes={self.cond_aux_keyframes}: a power >= 0, and > 0 only with arch.cond_aux > 0 "
                   f"(the regression it weights)"),
                  (not self.cond_aux_events or int(self.arch.get("cond_aux_starts", 0)) > 0,
                   "cond_aux_events: only with arch.cond_aux_starts > 0 (the steps it counts from each decision point)"),
                  (0 <= self.state_dropout < 1,
                   f"state_dropout is a fraction of the samples in [0, 1), got {self.state_dropout}"),
                  (self.frames in ("frozen", "learned", "patches"),
                   f"frames must be 'frozen', 'learned' or 'patches', got {self.frames!r}"),
                  (self.frame_size >= 16 and self.frame_size % 4 == 0 and self.keypoints >= 1 and self.frame_shift >= 0,
                   "frame_size must be a multiple of 4 and >= 16, keypoints >= 1, frame_shift >= 0"),
                  (self.frames != "patches" or (self.patch_grid >= 1 and self.patch_pool >= 1
                                                and self.frame_size % (self.patch_grid * self.patch_pool) == 0),
                   f"frames = 'patches': frame_size ({self.frame_size}) must be a multiple of patch_grid x patch_pool "
                   f"({self.patch_grid} x {self.patch_pool})")]
        for ok, message in checks:
            if not ok:
                raise ConfigError(message)
        for key in self.arch:
            if key not in ARCH_KEYS:
                raise ConfigError(_unknown(f"arch.{key}", [f"arch.{k}" for k in ARCH_KEYS]))
        if self.stage == "pretrain" and self.model == "groot_dit":
            raise ConfigError("stage 'pretrain' trains the world-model loss only; groot_dit has none "
                              "(use dust, dit_decoupled, mmdit_joint or flare)")

    @property
    def frame_rows(self) -> int:
        """Condition rows per camera that a frame encoder trained with the head writes (0: frozen frames)."""
        return {"frozen": 0, "learned": self.keypoints, "patches": self.patch_grid ** 2}[self.frames]

    def model_config(self, **dims) -> DustConfig:
        return DustConfig.from_dict({**PRESETS[self.preset].to_dict(), **self.arch, **dims})

    def to_dict(self) -> dict:
        return asdict(self)


def _unknown(key: str, known: list[str]) -> str:
    close = difflib.get_close_matches(key, known, n=1)
    return f"unknown config key {key!r}" + (f"; did you mean {close[0]!r}?" if close else "")


def _parse_value(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text   # a bare string


def load(path: str | Path | None = None, overrides: list[str] = (), base: dict | None = None) -> TrainConfig:
    """The config of file `path` (or `base`), with `key=value` overrides (dotted for arch.* and data.N.*)."""
    raw = dict(base or {})
    if path is not None:
        path = Path(path)
        try:
            raw.update(tomllib.loads(path.read_text()))
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read config ({exc.strerror})") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    known = [f.name for f in fields(TrainConfig)]
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected key=value")
        parts, value = key.strip().split("."), _parse_value(value.strip())
        if parts[0] == "arch" and len(parts) == 2:
            raw.setdefault("arch", {})[parts[1]] = value
        elif parts[0] == "data" and len(parts) == 3 and parts[1].isdigit():
            entries = raw.setdefault("data", [])
            if int(parts[1]) >= len(entries):
                raise ConfigError(f"--set {key}: the config has {len(entries)} [[data]] entries")
            entries[int(parts[1])][parts[2]] = value
        elif len(parts) == 1:
            raw[parts[0]] = value
        else:
            raise ConfigError(_unknown(key, known))
    for key in raw:
        if key not in known:
            raise ConfigError((f"{path}: " if path else "") + _unknown(key, known))
    try:
        return TrainConfig(**raw)
    except TypeError as exc:
        raise ConfigError(f"{path or 'config'}: {exc}") from None
