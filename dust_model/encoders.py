"""Token encoders and decoders shared by DUST and the baselines.

State and actions go through per-embodiment layers (indexed by embodiment id, as GR00T's
multi-embodiment encoders), so one head serves robots with different state and action spaces;
actions get 1-D sin-cos positions. Future-vision tokens go through a 3-layer SiLU MLP with 2-D
sin-cos positions over the token grid and come out of a 2-layer ReLU MLP (paper, appendix).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from dust_model.blocks import POS_FEATURES, CategorySpecificLinear, CategorySpecificMLP, CondEncoder, \
    TimestepEmbedder, sincos_1d, sincos_2d, timestep_features
from dust_model.config import DustConfig
from dust_model.flow import action_mse


class ActionEncoder(nn.Module):
    """GR00T's MultiEmbodimentActionEncoder: W1 a, concatenated with tau features, W2, swish, W3."""

    def __init__(self, cfg: DustConfig):
        super().__init__()
        n, w = cfg.num_embodiments, cfg.width
        self.w1 = CategorySpecificLinear(n, cfg.action_dim, w)
        self.w2 = CategorySpecificLinear(n, 2 * w, w)
        self.w3 = CategorySpecificLinear(n, w, w)
        self.register_buffer("pos", sincos_1d(cfg.chunk, w), persistent=False)

    def forward(self, actions: torch.Tensor, tau: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        a = self.w1(actions, emb)
        t = timestep_features(tau, a.shape[-1]).to(a.dtype)[:, None].expand_as(a)
        return self.w3(F.silu(self.w2(torch.cat([a, t], -1), emb)), emb) + self.pos


class VisionEncoder(nn.Module):
    def __init__(self, cfg: DustConfig):
        super().__init__()
        w = cfg.width
        self.mlp = nn.Sequential(nn.Linear(cfg.vision_dim, w), nn.SiLU(), nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w))
        self.register_buffer("pos", sincos_2d(cfg.grid, w), persistent=False)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.mlp(tokens) + self.pos


class VisionDecoder(nn.Sequential):
    def __init__(self, cfg: DustConfig):
        super().__init__(nn.Linear(cfg.width, cfg.width), nn.ReLU(), nn.Linear(cfg.width, cfg.vision_dim))


class FrameEncoder(nn.Module):
    """A frame encoder trained with the head: `features` of each camera's frame -> [B, n_cams * keypoints,
    feature_dim], then `project`: a Linear to the condition's channels plus a learned embedding of each row
    (camera, row), zero where the frame is absent. Subclasses call `_rows` (cameras, keypoints: rows per camera,
    size, text, feature_dim, out, embed) and set film."""

    def _rows(self, cfg: DustConfig, rows: int, feature_dim: int) -> None:
        """`rows` condition rows per camera of `feature_dim` features each, and their map to Phi_t's channels."""
        self.cameras, self.keypoints, self.size = cfg.frame_cameras, rows, cfg.frame_size
        self.text = (cfg.vision_dim, cfg.cond_dim - cfg.frame_cameras - 1)   # the text channels of Phi_t
        self.feature_dim = feature_dim
        self.out = nn.Linear(feature_dim, cfg.cond_dim)
        self.embed = nn.Parameter(0.02 * torch.randn(cfg.frame_cameras * rows, cfg.cond_dim))

    def _check(self, pixels: torch.Tensor) -> None:
        if pixels.shape[1] != self.cameras or pixels.shape[2] != self.size or pixels.shape[3] != self.size:
            raise ValueError(f"frames of shape {list(pixels.shape)}: the frame encoder takes "
                             f"[B, {self.cameras}, {self.size}, {self.size}, 3]")

    def project(self, feats: torch.Tensor, present: torch.Tensor | None = None,
                instruction: torch.Tensor | None = None) -> torch.Tensor:
        """features -> condition rows; `instruction` is for an encoder that FiLMs its tokens (the keypoint encoder
        FiLMs its conv blocks in `features` instead)."""
        tokens = self.out(feats) + self.embed
        return tokens if present is None else tokens * present.repeat_interleave(self.keypoints, 1)[..., None]


class PixelEncoder(FrameEncoder):
    """A frame encoder trained with the head: a small conv stack (stride 4 overall, GroupNorm, ReLU) per frame,
    then a spatial softmax (robomimic's, after Levine et al. 2016) giving `keypoints` expected image
    positions per camera, each with the feature map's average under its own attention.

    uint8 [B, n_cams, S, S, 3] -> [B, n_cams * keypoints, cond_dim]: token (camera c, keypoint j) is a Linear
    of (x, y, feature) plus a learned embedding of (c, j). The weights are shared by the cameras; which
    camera a token comes from is in its embedding (and in the condition's per-source channel).
    With `frame_film` each conv block's normalized output is scaled and shifted by a Linear of the instruction
    vector (FiLM, as RT-1 and BC-Z condition their image encoders on the task), zero-initialized so the
    encoder starts unconditioned: the keypoints can follow the object the instruction names.
    """

    def __init__(self, cfg: DustConfig):
        super().__init__()
        w, k = cfg.frame_width, cfg.keypoints
        g = math.gcd(8, w)
        self.conv = nn.Sequential(
            nn.Conv2d(3, w // 2, 5, stride=2, padding=2), nn.GroupNorm(math.gcd(8, w // 2), w // 2), nn.ReLU(),
            nn.Conv2d(w // 2, w, 3, padding=1), nn.GroupNorm(g, w), nn.ReLU(),
            nn.Conv2d(w, w, 3, stride=2, padding=1), nn.GroupNorm(g, w), nn.ReLU(),
            nn.Conv2d(w, w, 3, padding=1))
        self.film = None
        text = (cfg.vision_dim, cfg.cond_dim - cfg.frame_cameras - 1)   # the text channels of Phi_t
        if cfg.frame_film:
            if text[1] <= text[0]:
                raise ValueError(f"frame_film needs text channels in the condition (cond_dim {cfg.cond_dim}, "
                                 f"vision_dim {cfg.vision_dim}, {cfg.frame_cameras} cameras)")
            widths = [m.num_channels for m in self.conv if isinstance(m, nn.GroupNorm)]
            self.film = nn.ModuleList(nn.Linear(text[1] - text[0], 2 * c) for c in widths)
            for lin in self.film:
                nn.init.zeros_(lin.weight), nn.init.zeros_(lin.bias)
        self.logits = nn.Conv2d(w, k, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))
        side = cfg.frame_size // 4
        r = (torch.arange(side, dtype=torch.float32) + 0.5) / side * 2 - 1
        yy, xx = torch.meshgrid(r, r, indexing="ij")
        self.register_buffer("coords", torch.stack([xx.reshape(-1), yy.reshape(-1)], -1), persistent=False)
        self._rows(cfg, k, 2 + w)

    def forward(self, pixels: torch.Tensor, present: torch.Tensor | None = None,
                instruction: torch.Tensor | None = None) -> torch.Tensor:
        """present: bool [B, n_cams], the frames to encode (the others' tokens are zero: a camera a sample
        lacks, or one no dataset of the mixture has, costs nothing). instruction: [B, D_t], with frame_film."""
        return self.project(self.features(pixels, present, instruction), present)

    def features(self, pixels: torch.Tensor, present: torch.Tensor | None = None,
                 instruction: torch.Tensor | None = None) -> torch.Tensor:
        """-> [B, n_cams * keypoints, 2 + w]: each keypoint's expected (x, y) and the features under it."""
        self._check(pixels)
        b, n, s = pixels.shape[0], pixels.shape[1], pixels.shape[2]
        flat = pixels.reshape(b * n, s, s, 3)
        keep = None if present is None or bool(present.all()) else present.reshape(-1).nonzero()[:, 0]
        x = (flat if keep is None else flat[keep]).permute(0, 3, 1, 2).float().div(127.5).sub(1.0)
        if self.film is None:
            feat = self.conv(x).flatten(2)                                 # [m, w, h*w]
        else:
            if instruction is None:
                raise ValueError("frame_film: the frame encoder needs the instruction vector")
            text = instruction.repeat_interleave(n, 0)
            text = text if keep is None else text[keep]
            films = iter(self.film)
            for layer in self.conv:
                x = layer(x)
                if isinstance(layer, nn.GroupNorm):
                    gamma, beta = next(films)(text).chunk(2, -1)
                    x = x * (1 + gamma[:, :, None, None]) + beta[:, :, None, None]
            feat = x.flatten(2)
        att = (self.logits.weight[:, :, 0, 0] @ feat + self.logits.bias[:, None]) / self.log_temperature.exp()
        att = att.softmax(-1)                                              # [m, k, h*w]
        where = att @ self.coords                                          # [m, k, 2] expected (x, y) in [-1, 1]
        what = att @ feat.transpose(1, 2)                                  # [m, k, w]
        feats = torch.cat([where, what], -1)
        if keep is not None:
            feats = feats.new_zeros(b * n, *feats.shape[1:]).index_copy(0, keep, feats)
        return feats.reshape(b, n * self.keypoints, -1)


class PatchEncoder(FrameEncoder):
    """ViT's patch embedding over the raw frame, trained with the head, and nothing else: no conv stack, no frozen
    tower. Each camera's S x S frame is cut into a g x g grid of cells (g^2 = `keypoints`, the rows it writes), each
    cell area-averaged to p x p pixels (p = `patch_pool`; RGB in [-1, 1]); token (camera c, cell j) is a Linear of
    those 3 p^2 values and the cell's fixed 2-D sin-cos position, plus a learned embedding of (c, j).

    What a random frozen tower may blur (a cube's colour, a few pixels wide) reaches the head as it is in the frame:
    p = 4 on 96 x 96 frames at g = 4 keeps 6 x 6-pixel averages. uint8 [B, n_cams, S, S, 3] -> [B, n_cams g^2, D_c].
    With `frame_film` each token is FiLM'd by a zero-initialized Linear of the instruction vector (`project`).
    """

    def __init__(self, cfg: DustConfig):
        super().__init__()
        g, p = round(cfg.keypoints ** 0.5), cfg.patch_pool
        if g * g != cfg.keypoints or p < 1 or cfg.frame_size % (g * p):
            raise ValueError(f"patches: {cfg.keypoints} rows per camera must be a square grid g x g, and the frame "
                             f"size {cfg.frame_size} a multiple of g * patch_pool ({g} x {p})")
        self.grid, self.pool, self.film = g, p, None
        self.register_buffer("cells", sincos_2d(g, POS_FEATURES), persistent=False)
        self._rows(cfg, g * g, 3 * p * p + POS_FEATURES)
        if cfg.frame_film:   # each cell's token FiLM'd by the instruction, before the condition encoder
            if self.text[1] <= self.text[0]:
                raise ValueError(f"frame_film needs text channels in the condition (cond_dim {cfg.cond_dim}, "
                                 f"vision_dim {cfg.vision_dim}, {cfg.frame_cameras} cameras)")
            self.film = nn.Linear(self.text[1] - self.text[0], 2 * cfg.cond_dim)
            nn.init.zeros_(self.film.weight), nn.init.zeros_(self.film.bias)

    def forward(self, pixels: torch.Tensor, present: torch.Tensor | None = None,
                instruction: torch.Tensor | None = None) -> torch.Tensor:
        return self.project(self.features(pixels, present), present, instruction)

    def project(self, feats: torch.Tensor, present: torch.Tensor | None = None,
                instruction: torch.Tensor | None = None) -> torch.Tensor:
        """The cells' tokens; with `frame_film` each x becomes x (1 + gamma) + beta, a Linear of the instruction
        vector [B, D_t] (zero-initialized: a run starts as without it)."""
        if self.film is None:
            return super().project(feats, present)
        if instruction is None:
            raise ValueError("frame_film: the frame encoder needs the instruction vector")
        gamma, beta = self.film(instruction.to(feats.dtype)).chunk(2, -1)
        tokens = (self.out(feats) + self.embed) * (1 + gamma[:, None]) + beta[:, None]
        return tokens if present is None else tokens * present.repeat_interleave(self.keypoints, 1)[..., None]

    def features(self, pixels: torch.Tensor, present: torch.Tensor | None = None,
                 instruction: torch.Tensor | None = None) -> torch.Tensor:
        """-> [B, n_cams g^2, 3 p^2 + POS_FEATURES]: each cell's pooled pixels and its position (zeros for a frame
        not present)."""
        self._check(pixels)
        b, n, s = pixels.shape[0], pixels.shape[1], pixels.shape[2]
        g, p = self.grid, self.pool
        x = pixels.reshape(b * n, s, s, 3).permute(0, 3, 1, 2).float().div(127.5).sub(1.0)
        x = F.avg_pool2d(x, s // (g * p))                                   # [m, 3, g p, g p]
        x = x.reshape(b * n, 3, g, p, g, p).permute(0, 2, 4, 3, 5, 1).reshape(b * n, g * g, 3 * p * p)
        feats = torch.cat([x, self.cells.to(x.dtype).expand(b * n, -1, -1)], -1)
        if present is not None:
            feats = feats * present.reshape(-1)[:, None, None].to(feats.dtype)
        return feats.reshape(b, n * g * g, -1)


FRAME_ENCODERS = {"keypoints": PixelEncoder, "patches": PatchEncoder}


class CondFiLM(nn.Module):
    """FiLM of the condition's frame tokens by the instruction (RT-1 and BC-Z condition their image features
    on the instruction so; here the frozen tower's tokens, after the condition encoder). The instruction
    vector is the mean of its text tokens' channels (MiniLM's sentence pooling), read from Phi_t before the
    encoder: its text tokens are those of the last source channel, its text channels [D_v, D_c - sources).
    Every real frame token x becomes x (1 + gamma) + beta; the text tokens and padding pass unchanged. The
    map starts at zero (the identity), so a run starts as without it."""

    def __init__(self, cfg: DustConfig):
        super().__init__()
        self.text = (cfg.vision_dim, cfg.cond_dim - cfg.cond_film_sources)
        if cfg.cond_film_sources < 2 or self.text[1] <= self.text[0]:
            raise ValueError(f"cond_film needs a frame source and text channels in the condition (cond_dim "
                             f"{cfg.cond_dim}, vision_dim {cfg.vision_dim}, {cfg.cond_film_sources} sources)")
        self.map = nn.Linear(self.text[1] - self.text[0], 2 * cfg.cond_out)
        nn.init.zeros_(self.map.weight), nn.init.zeros_(self.map.bias)

    def forward(self, raw: torch.Tensor, mask: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """raw: Phi_t [B, N_c, D_c] as built; cond: the encoder's output [B, N_c, cond_out] -> the same, FiLM'd."""
        is_text, instruction = instruction_vector(raw, mask, self.text)
        gamma, beta = self.map(instruction.to(cond.dtype)).chunk(2, -1)
        frame = (mask & ~is_text)[..., None].to(cond.dtype)
        return cond + frame * (cond * gamma[:, None] + beta[:, None])


def text_rows(raw: torch.Tensor) -> torch.Tensor:
    """Phi_t as the loader built it [B, N_c, D_c] -> which rows are the instruction's [B, N_c]: those of the last
    source channel."""
    return raw[..., -1] > 0.5


def instruction_vector(raw: torch.Tensor, mask: torch.Tensor, text: tuple[int, int]):
    """Phi_t as the loader built it [B, N_c, D_c] -> (which rows are text [B, N_c]: those of the last source
    channel, the instruction vector [B, hi - lo]: the mean of its text tokens' channels [lo, hi), MiniLM's
    sentence pooling)."""
    is_text = text_rows(raw)
    m = (mask & is_text)[..., None].to(raw.dtype)
    return is_text, (raw[..., text[0]:text[1]] * m).sum(1) / m.sum(1).clamp(min=1)


class CondQuery(nn.Module):
    """The instruction as the query of a cross-attention over the condition's frame tokens, after the condition
    encoder: what the frames hold where the instruction points, added to each of its text tokens.

    The head's own tokens can reach a named object only in two hops (read the instruction into its stream, then
    look for what it names); here the instruction itself does the looking, as a Perceiver readout or BLIP-2's
    Q-Former does with a text-conditioned query. `bench/binding_probe.py` (bench/diagnosis_notes.md, note 53): trained
    directly on the named object's place from 400 layouts per task, one such cross-attention over the raw frame cells
    chooses the named object on new layouts in 74% of them, two self-attention layers over cells and words together in
    62% (chance 42%); in the policy it did not move the choice off chance (note 55). The instruction vector is read
    as CondFiLM reads it; the output map starts at zero (the identity), so a run starts as without it, and with
    classifier-free guidance the readout goes when the text tokens are masked."""

    def __init__(self, cfg: DustConfig):
        super().__init__()
        self.text = (cfg.vision_dim, cfg.cond_dim - cfg.cond_query_sources)
        if cfg.cond_query_sources < 2 or self.text[1] <= self.text[0]:
            raise ValueError(f"cond_query needs a frame source and text channels in the condition (cond_dim "
                             f"{cfg.cond_dim}, vision_dim {cfg.vision_dim}, {cfg.cond_query_sources} sources)")
        d = cfg.cond_out
        self.query = nn.Linear(self.text[1] - self.text[0], d)
        self.attn = nn.MultiheadAttention(d, math.gcd(d, cfg.heads), batch_first=True)
        nn.init.zeros_(self.attn.out_proj.weight), nn.init.zeros_(self.attn.out_proj.bias)

    def forward(self, raw: torch.Tensor, mask: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """raw: Phi_t [B, N_c, D_c] as built; cond: the encoder's output [B, N_c, cond_out] -> the same, each text
        token plus the readout."""
        is_text, instruction = instruction_vector(raw, mask, self.text)
        frame = mask & ~is_text
        seen = frame.any(1)                         # a sample with no frame token reads nothing
        keys = torch.where(seen[:, None], ~frame, False)
        q = self.query(instruction.to(cond.dtype))[:, None]
        read = self.attn(q, cond, cond, key_padding_mask=keys, need_weights=False)[0] * seen[:, None, None]
        return cond + (mask & is_text)[..., None].to(cond.dtype) * read


class Encoders(nn.Module):
    """Everything around the transformer: condition, state, action and vision in; action and vision out."""

    def __init__(self, cfg: DustConfig, vision: bool = True):
        super().__init__()
        n, w = cfg.num_embodiments, cfg.width
        self.num_embodiments = n
        self.cond = CondEncoder(cfg.cond_dim, cfg.cond_layers, cfg.heads, cfg.cond_width, cfg.cond_whiten,
                                cfg.cond_pos_cameras, cfg.grid)
        if cfg.frame_encoder not in FRAME_ENCODERS:
            raise ValueError(f"frame_encoder must be one of {', '.join(FRAME_ENCODERS)}, got {cfg.frame_encoder!r}")
        self.frames = FRAME_ENCODERS[cfg.frame_encoder](cfg) if cfg.frame_cameras else None
        self.cond_film = CondFiLM(cfg) if cfg.cond_film_sources else None
        self.cond_query = CondQuery(cfg) if cfg.cond_query_sources else None
        self.frame_aux = None
        if cfg.frame_cameras and cfg.frame_aux > 0:
            # robomimic's BC-MSE head on the keypoints, the instruction and the state: a direct, noise-free
            # gradient to the encoder (the flow loss gives it a weak one: the head can learn to ignore it)
            text = self.frames.text[1] - self.frames.text[0]
            width = cfg.frame_cameras * cfg.keypoints * self.frames.feature_dim + text + cfg.state_dim
            self.frame_aux = nn.Sequential(nn.Linear(width, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(),
                                           nn.Linear(256, cfg.chunk * cfg.action_dim))
        self.aux_weight = cfg.frame_aux
        self._aux = None
        self.cond_aux = None
        if cfg.cond_aux > 0:   # the chunk from the condition alone (its text tokens' mean), no state: see DustConfig
            out = (CategorySpecificLinear(n, 256, cfg.chunk * cfg.action_dim) if cfg.cond_aux_embodiment
                   else nn.Linear(256, cfg.chunk * cfg.action_dim))
            self.cond_aux = nn.Sequential(nn.Linear(cfg.cond_out, 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(), out)
        self.cond_aux_weight, self.chunk, self.action_dim = cfg.cond_aux, cfg.chunk, cfg.action_dim
        self.cond_aux_starts = cfg.cond_aux_starts
        self._cond_aux = None
        self.state = CategorySpecificMLP(n, cfg.state_dim, cfg.hidden, w)
        self.action = ActionEncoder(cfg)
        self.action_out = CategorySpecificMLP(n, w, cfg.hidden, cfg.action_dim)
        self.t_action = TimestepEmbedder(w)
        if vision:
            self.vision = VisionEncoder(cfg)
            self.vision_out = VisionDecoder(cfg)
            self.t_vision = TimestepEmbedder(w)

    def check(self, embodiment: torch.Tensor) -> None:
        if embodiment.numel() and (int(embodiment.max()) >= self.num_embodiments or int(embodiment.min()) < 0):
            raise ValueError(f"embodiment ids {sorted(set(embodiment.tolist()))} outside the model's "
                             f"{self.num_embodiments} embodiment slots (num_embodiments)")

    def condition(self, batch: dict) -> torch.Tensor:
        """Phi_t through the condition encoder; a learned frame encoder first writes the camera rows."""
        cond, mask = batch["cond"], batch["cond_mask"]
        given = cond   # the loader's rows: which are text is read from these, not from what an encoder wrote
        if self.frames is not None:
            if "pixels" not in batch:
                raise ValueError("this model encodes the frames itself: the batch needs `pixels` (uint8 frames)")
            rows, k = self.frames.cameras * self.frames.keypoints, self.frames.keypoints
            present, instruction = mask[:, :rows:k], None   # a camera's rows share its mask
            if self.frames.film is not None or self.frame_aux is not None:
                # the instruction vector: the mean of its token states (MiniLM's sentence pooling)
                lo, hi = self.frames.text
                m = mask[:, rows:, None].to(cond.dtype)
                instruction = (cond[:, rows:, lo:hi] * m).sum(1) / m.sum(1).clamp(min=1)
            feats = self.frames.features(batch["pixels"], present, instruction if self.frames.film is not None else None)
            learned = self.frames.project(feats, present, instruction)
            if self.frame_aux is not None and self.training and "action" in batch:
                x = torch.cat([feats.flatten(1), instruction, batch["state"] * batch["state_mask"]], -1)
                pred = self.frame_aux(x).view_as(batch["action"])
                self._aux = action_mse(pred, batch["action"], batch["action_mask"])
            cond = torch.cat([cond[:, :rows] + learned.to(cond.dtype), cond[:, rows:]], 1)
        out = self.cond(cond, mask)
        out = out if self.cond_film is None else self.cond_film(given, mask, out)
        out = out if self.cond_query is None else self.cond_query(given, mask, out)
        if self.cond_aux is not None and self.training and "action" in batch:
            pred = self.cond_regression(batch["cond"], mask, out, batch["embodiment"])
            mk = batch["action_mask"]
            if self.cond_aux_starts:   # `since`: steps since the last decision point (the trainer's cond_aux_events)
                if "t" not in batch and "since" not in batch:
                    raise ValueError("cond_aux_starts: the batch needs `t` (each sample's control step in its episode)")
                mk = mk & (batch.get("since", batch.get("t")) < self.cond_aux_starts)[:, None, None]
            # the trainer's per-sample weights (cond_aux_keyframes), if any
            self._cond_aux = action_mse(pred, batch["action"], mk, batch.get("cond_weight"))
        return out

    def cond_regression(self, given: torch.Tensor, mask: torch.Tensor, out: torch.Tensor,
                        embodiment: torch.Tensor | None = None) -> torch.Tensor:
        """`arch.cond_aux`'s chunk [B, k, d_a] (normalized), regressed from the mean of the condition's text tokens
        (of all its real tokens where a sample has no text): given, Phi_t as the loader built it; out, the condition
        as `condition` returns it; embodiment [B], the ids arch.cond_aux_embodiment's output layer picks (None: 0).
        bench/binding_probe.py --policy scores the way it points on new layouts."""
        if self.cond_aux is None:
            raise ValueError("this model has no condition regression head (arch.cond_aux = 0)")
        pick = mask & text_rows(given)
        pick = torch.where(pick.any(1, keepdim=True), pick, mask)[..., None].to(out.dtype)
        pooled = (out * pick).sum(1) / pick.sum(1).clamp(min=1)
        if isinstance(self.cond_aux[-1], CategorySpecificLinear):
            ids = torch.zeros(len(out), dtype=torch.long, device=out.device) if embodiment is None else embodiment
            return self.cond_aux[-1](self.cond_aux[:-1](pooled), ids).view(len(out), self.chunk, self.action_dim)
        return self.cond_aux(pooled).view(len(out), self.chunk, self.action_dim)

    def with_aux(self, total: torch.Tensor, parts: dict) -> tuple[torch.Tensor, dict]:
        """Add the frame encoder's auxiliary loss of this forward pass (if any) to a model's loss and parts."""
        aux, self._aux = self._aux, None
        if aux is not None:
            total, parts = total + self.aux_weight * aux, {**parts, "frame_bc": aux.detach()}
        aux, self._cond_aux = self._cond_aux, None
        if aux is not None:
            total, parts = total + self.cond_aux_weight * aux, {**parts, "cond_bc": aux.detach()}
        return total, parts

    def action_tokens(self, state, state_mask, actions, tau_a, emb) -> torch.Tensor:
        """[B, 1 + k, width]: the state token, then the noisy action tokens."""
        s = self.state(state * state_mask, emb)[:, None]
        return torch.cat([s, self.action(actions, tau_a, emb)], 1)
