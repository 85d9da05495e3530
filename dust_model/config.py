"""One config for every variant: a few architecture dials (the preset) and the data's dimensions.

A preset sets width, heads and depth; the data (the loader's dims) sets the token sizes.
`paper` follows GR00T N1.5's action head (inner dim 1536 = 32 heads x 48, encoders' hidden 1024,
32 embodiment slots, 32 future tokens for the baselines) with DUST's split of 16 layers into
12 MMDiT + 4 per-stream DiT blocks, and the paper's streams (k = 16 actions, 64 vision tokens of
a SigLIP-2 So400m tower, Eagle-2's 2048-wide condition).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

MODELS = ("dust", "groot_dit", "flare", "dit_decoupled", "mmdit_joint")


@dataclass(frozen=True)
class DustConfig:
    # architecture (the preset)
    width: int = 128
    heads: int = 4
    mmdit_layers: int = 6          # joint two-stream blocks (DUST); the baselines' DiT has mmdit + dit layers
    dit_layers: int = 2            # per-stream blocks after the MMDiT stack
    ff_mult: int = 4
    hidden: int = 128              # hidden width of the per-embodiment state/action encoders and decoders
    cond_layers: int = 0           # self-attention layers over the condition before the head (GR00T's vl_self_attention)
    cond_width: int = 0            # project the condition to this width first (0: keep D_c)
    cond_whiten: bool = False      # ZCA-whiten the condition's frame and text channels by the training data's statistics
    future_tokens: int = 16        # learnable future tokens of the GR00T-style DiT and FLARE
    num_embodiments: int = 8       # slots of the category-specific layers; embodiment ids must be below it
    # data dimensions
    state_dim: int = 8
    action_dim: int = 8
    chunk: int = 8                 # k
    vision_tokens: int = 16        # N_v, a square grid
    vision_dim: int = 64           # D_v
    cond_dim: int = 64             # D_c
    # a frame encoder trained with the head (0 cameras: none; the condition's frame tokens are frozen)
    frame_cameras: int = 0         # cameras it encodes, in the condition layout's order
    frame_size: int = 64           # S: frames arrive as uint8 [S, S, 3]
    keypoints: int = 16            # spatial-softmax keypoints per camera: the condition rows it writes
    frame_width: int = 32          # channels of its conv stack
    frame_film: bool = False       # FiLM its conv blocks (patches: its cell tokens) by the instruction (the mean of
                                   # its text tokens), as RT-1
    frame_aux: float = 0.0         # weight of an auxiliary MSE regression of the chunk from its keypoints (0: none)
    # weight of an auxiliary MSE regression of the action chunk from the condition alone (the mean of its text tokens
    # after the condition encoder, its query and FiLM; no state): a direct gradient to the reader of the frames and
    # the instruction, which the flow loss reaches only through the head (0: none; encoders.Encoders.condition)
    cond_aux: float = 0.0
    # > 0: that regression counts only each episode's first cond_aux_starts samples (the batch's `t` below it): the
    # decisions, where the instruction and the frames say which way to set off; later samples' chunks follow mostly
    # from the state, which the regression does not see (0: every sample)
    cond_aux_starts: int = 0
    # that regression's output layer one per embodiment (GR00T's CategorySpecificLinear, as the action decoder's):
    # the same instruction and scene ask different chunks of a robot and of a human hand, and one shared map is
    # pulled toward both (False: one map for every embodiment)
    cond_aux_embodiment: bool = False
    # which encoder: "keypoints" (the conv stack and spatial softmax) or "patches" (ViT's patch embedding of the raw
    # frame: sqrt(keypoints) x sqrt(keypoints) cells, each area-averaged to patch_pool x patch_pool pixels)
    frame_encoder: str = "keypoints"
    patch_pool: int = 4
    # FiLM of the condition's frame tokens by the instruction (the mean of its text tokens), after the condition
    # encoder: the layout's sources (cameras + 1 for the text) when on, 0 off (encoders.CondFiLM)
    cond_film_sources: int = 0
    # the instruction as a query over the condition's frame tokens, its readout added to the text tokens: the
    # layout's sources when on, 0 off (encoders.CondQuery)
    cond_query_sources: int = 0
    # positions of the condition's frame tokens: the cameras whose grid^2 frame rows lead Phi_t get a learned map of
    # their cell's 2-D sin-cos position added after the condition encoder's projection (0: none; blocks.CondEncoder)
    cond_pos_cameras: int = 0
    # objective
    lambda_wm: float = 1.0
    # rows without actions (action-free video, `actions = false`) train the condition path through their
    # world-model loss; False stops their gradient at the condition (they still train the streams)
    free_cond_grad: bool = True
    lambda_align: float = 0.2      # FLARE's alignment weight
    align_layer: int = -1          # FLARE: the DiT layer whose future-token activations are aligned; -1 = the middle
    beta_s: float = 0.999

    @property
    def head_dim(self) -> int:
        return self.width // self.heads

    @property
    def cond_out(self) -> int:
        """Width of the condition tokens the blocks cross-attend to."""
        return self.cond_width or self.cond_dim

    @property
    def grid(self) -> int:
        side = round(self.vision_tokens ** 0.5)
        if side * side != self.vision_tokens:
            raise ValueError(f"vision_tokens={self.vision_tokens}: the future-vision tokens must form a square grid")
        return side

    def __post_init__(self):
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")
        if self.cond_aux_starts < 0 or (self.cond_aux_starts and self.cond_aux <= 0):
            raise ValueError(f"cond_aux_starts={self.cond_aux_starts}: a number of first steps >= 0, and > 0 only with "
                             f"cond_aux > 0 (the regression it restricts)")
        if self.cond_aux_embodiment and self.cond_aux <= 0:
            raise ValueError("cond_aux_embodiment: only with cond_aux > 0 (the regression whose output it splits)")
        self.grid  # noqa: B018 (validates)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "DustConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown model config keys: {', '.join(unknown)}")
        return cls(**d)

    def with_data(self, **dims) -> "DustConfig":
        return replace(self, **dims)


PRESETS = {
    "paper": DustConfig(width=1536, heads=32, mmdit_layers=12, dit_layers=4, hidden=1024, cond_layers=4,
                        future_tokens=32, num_embodiments=32, state_dim=64, action_dim=32, chunk=16,
                        vision_tokens=64, vision_dim=1152, cond_dim=2048),
    "small": DustConfig(width=128, heads=4, mmdit_layers=6, dit_layers=2, hidden=128, future_tokens=16,
                        num_embodiments=8),
    "tiny": DustConfig(width=32, heads=2, mmdit_layers=2, dit_layers=1, hidden=32, future_tokens=4,
                       num_embodiments=8, state_dim=4, action_dim=3, chunk=4, vision_tokens=4, vision_dim=8,
                       cond_dim=12),
}


def preset(name: str, **overrides) -> DustConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)
