"""Token encoders and decoders shared by DUST and the baselines.

State and actions go through per-embodiment layers (indexed by embodiment id, as GR00T's
multi-embodiment encoders), so one head serves robots with different state and action spaces;
actions get 1-D sin-cos positions. Future-vision tokens go through a 3-layer SiLU MLP with 2-D
sin-cos positions over the token grid and come out of a 2-layer ReLU MLP (paper, appendix).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dust_model.blocks import CategorySpecificLinear, CategorySpecificMLP, CondEncoder, TimestepEmbedder, sincos_1d, \
    sincos_2d, timestep_features
from dust_model.config import DustConfig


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


class Encoders(nn.Module):
    """Everything around the transformer: condition, state, action and vision in; action and vision out."""

    def __init__(self, cfg: DustConfig, vision: bool = True):
        super().__init__()
        n, w = cfg.num_embodiments, cfg.width
        self.num_embodiments = n
        self.cond = CondEncoder(cfg.cond_dim, cfg.cond_layers, cfg.heads, cfg.cond_width)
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

    def action_tokens(self, state, state_mask, actions, tau_a, emb) -> torch.Tensor:
        """[B, 1 + k, width]: the state token, then the noisy action tokens."""
        s = self.state(state * state_mask, emb)[:, None]
        return torch.cat([s, self.action(actions, tau_a, emb)], 1)
