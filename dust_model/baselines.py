"""Baselines and ablations on the same encoders, condition and data as DUST.

- `GrootDiT`: GR00T-N1.5-style action expert. One DiT over [state token, learnable future tokens,
  action tokens], AdaLN from tau_A alone, self-attention interleaved with cross-attention to
  Phi_t, flow matching on actions only. Its depth is DUST's mmdit_layers + dit_layers.
- `Flare` (`GrootDiT(align=True)`): the same DiT plus FLARE's implicit world model: the future
  tokens' activations after the middle layer go through a small REPA-style MLP and are aligned by
  cosine similarity with the future embedding (average-pooled over tokens to the future-token
  count); loss L_A + lambda_align L_align. Not the paper's Q-Former: the DUST paper re-implements
  FLARE the same way, on the same world-model target.
- `DiTDecoupled`: the Table 6a ablation "DiT + decoupled noise": one shared stream over
  [state, actions, vision] (shared weights everywhere), but each token's AdaLN is driven by the
  timestep embedding of its own modality.
- "MMDiT + joint noise" is `DUST(cfg, joint_tau=True)` (dust.py).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dust_model import flow, sampling
from dust_model.blocks import DiTBlock, FinalLayer, interleaved
from dust_model.config import DustConfig
from dust_model.encoders import Encoders


def _dit(cfg: DustConfig) -> nn.ModuleList:
    depth = cfg.mmdit_layers + cfg.dit_layers
    return nn.ModuleList(DiTBlock(cfg.width, cfg.heads, cfg.ff_mult, interleaved(i), cfg.cond_out) for i in range(depth))


class GrootDiT(nn.Module):
    def __init__(self, cfg: DustConfig, align: bool = False):
        super().__init__()
        self.cfg, self.align = cfg, align
        self.enc = Encoders(cfg, vision=False)
        self.future_tokens = nn.Parameter(0.02 * torch.randn(cfg.future_tokens, cfg.width))
        self.blocks = _dit(cfg)
        self.final = FinalLayer(cfg.width)
        if align:
            hidden = min(4 * cfg.width, 2048)
            self.align_layer = len(self.blocks) // 2 - 1 if cfg.align_layer < 0 else cfg.align_layer
            self.projector = nn.Sequential(nn.Linear(cfg.width, hidden), nn.SiLU(), nn.Linear(hidden, hidden),
                                           nn.SiLU(), nn.Linear(hidden, cfg.vision_dim))

    def velocity(self, batch: dict, actions: torch.Tensor, tau_a: torch.Tensor):
        enc, emb, mask, nf = self.enc, batch["embodiment"], batch["cond_mask"], self.cfg.future_tokens
        cond = enc.condition(batch)
        t = enc.t_action(tau_a)
        a = enc.action_tokens(batch["state"], batch["state_mask"], actions, tau_a, emb)
        x = torch.cat([a[:, :1], self.future_tokens.expand(a.shape[0], -1, -1), a[:, 1:]], 1)
        aligned = None
        for i, block in enumerate(self.blocks):
            (x,) = block([x], [t], cond, mask)
            if self.align and i == self.align_layer:
                aligned = self.projector(x[:, 1:1 + nf])
        return enc.action_out(self.final(x[:, 1 + nf:], t), emb), aligned

    def loss(self, batch: dict, generator: torch.Generator | None = None):
        self.enc.check(batch["embodiment"])
        l_a, aligned = flow.action_loss(self, batch, self.cfg.beta_s, generator)
        if not self.align:
            return self.enc.with_aux(l_a, {"action": l_a.detach()})
        target = F.adaptive_avg_pool1d(batch["future"].float().transpose(1, 2), self.cfg.future_tokens).transpose(1, 2)
        cos = F.cosine_similarity(aligned.float(), target, dim=-1).mean(-1)
        keep = batch["future_mask"].float()
        l_align = ((1 - cos) * keep).sum() / keep.sum().clamp(min=1)
        return self.enc.with_aux(l_a + self.cfg.lambda_align * l_align, {"action": l_a.detach(), "align": l_align.detach()})

    def sample(self, batch: dict, steps: int = 4, q: int = 1, mode: str = "joint",
               generator: torch.Generator | None = None, guidance: float = 1.0) -> dict:
        self.enc.check(batch["embodiment"])
        if q != 1 or mode not in ("joint", "zero_vision"):
            raise ValueError(f"{'flare' if self.align else 'groot_dit'} samples actions only: q = 1 and no "
                             f"{mode} mode")
        return sampling.actions_only(self, batch, steps, generator, guidance)


class DiTDecoupled(nn.Module):
    def __init__(self, cfg: DustConfig):
        super().__init__()
        self.cfg = cfg
        self.enc = Encoders(cfg)
        self.blocks = _dit(cfg)
        self.final = FinalLayer(cfg.width)

    def velocity(self, batch: dict, actions, tau_a, future, tau_o):
        enc, emb, mask = self.enc, batch["embodiment"], batch["cond_mask"]
        cond = enc.condition(batch)
        a = enc.action_tokens(batch["state"], batch["state_mask"], actions, tau_a, emb)
        o = enc.vision(future)
        n_a = a.shape[1]
        x = torch.cat([a, o], 1)
        ta, to = enc.t_action(tau_a), enc.t_vision(tau_o)
        t = torch.cat([ta[:, None].expand(-1, n_a, -1), to[:, None].expand(-1, o.shape[1], -1)], 1)  # per token
        for block in self.blocks:
            (x,) = block([x], [t], cond, mask)
        x = self.final(x, t)
        return enc.action_out(x[:, 1:n_a], emb), enc.vision_out(x[:, n_a:])

    def loss(self, batch: dict, generator: torch.Generator | None = None):
        self.enc.check(batch["embodiment"])
        return self.enc.with_aux(*flow.dual_loss(self, batch, False, self.cfg.lambda_wm, self.cfg.beta_s, generator))

    def sample(self, batch: dict, steps: int = 4, q: int = 1, mode: str = "joint",
               generator: torch.Generator | None = None, guidance: float = 1.0) -> dict:
        self.enc.check(batch["embodiment"])
        return sampling.dual(self, batch, steps, q, mode, generator, guidance)
