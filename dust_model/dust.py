"""DUST: a dual-stream diffusion head over frozen condition tokens (paper, section 3).

Action stream = [state token, k action tokens]; vision stream = N_v future-embedding tokens.
Each stream has its own timestep embedding (tau_A, tau_o) driving its own AdaLN-Zero in every
block. The streams pass through `mmdit_layers` MMDiT blocks (joint attention over both streams
alternating with cross-attention to Phi_t), then `dit_layers` DiT blocks each, and out through
their decoders as velocities. `joint_tau=True` is the "MMDiT + joint noise" ablation: one tau
for both modalities in training and sampling.
"""
from __future__ import annotations

import torch
from torch import nn

from dust_model import flow, sampling
from dust_model.blocks import DiTBlock, FinalLayer, MMDiTBlock, interleaved
from dust_model.config import DustConfig
from dust_model.encoders import Encoders


class DUST(nn.Module):
    def __init__(self, cfg: DustConfig, joint_tau: bool = False):
        super().__init__()
        self.cfg, self.joint_tau = cfg, joint_tau
        w, h, f, c = cfg.width, cfg.heads, cfg.ff_mult, cfg.cond_out
        self.enc = Encoders(cfg)
        self.mmdit = nn.ModuleList(MMDiTBlock(w, h, f, interleaved(i), c) for i in range(cfg.mmdit_layers))
        self.action_dit = nn.ModuleList(DiTBlock(w, h, f, interleaved(i), c) for i in range(cfg.dit_layers))
        self.vision_dit = nn.ModuleList(DiTBlock(w, h, f, interleaved(i), c) for i in range(cfg.dit_layers))
        self.action_final = FinalLayer(w)
        self.vision_final = FinalLayer(w)

    def velocity(self, batch: dict, actions: torch.Tensor, tau_a: torch.Tensor, future: torch.Tensor,
                 tau_o: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        enc, emb, mask = self.enc, batch["embodiment"], batch["cond_mask"]
        cond = enc.condition(batch)
        if self.training and not self.cfg.free_cond_grad:   # action-free rows leave the condition path untrained
            cond = torch.where(flow.has_action(batch)[:, None, None], cond, cond.detach())
        ta, to = enc.t_action(tau_a), enc.t_vision(tau_o)   # each stream's own timestep embedding
        a = enc.action_tokens(batch["state"], batch["state_mask"], actions, tau_a, emb)
        o = enc.vision(future)
        for block in self.mmdit:
            a, o = block([a, o], [ta, to], cond, mask)
        for block in self.action_dit:
            (a,) = block([a], [ta], cond, mask)
        for block in self.vision_dit:
            (o,) = block([o], [to], cond, mask)
        v_a = enc.action_out(self.action_final(a[:, 1:], ta), emb)
        return v_a, enc.vision_out(self.vision_final(o, to))

    def loss(self, batch: dict, generator: torch.Generator | None = None):
        self.enc.check(batch["embodiment"])
        return self.enc.with_aux(*flow.dual_loss(self, batch, self.joint_tau, self.cfg.lambda_wm, self.cfg.beta_s,
                                                 generator))

    def sample(self, batch: dict, steps: int = 4, q: int = 1, mode: str = "joint",
               generator: torch.Generator | None = None, guidance: float = 1.0) -> dict:
        self.enc.check(batch["embodiment"])
        if self.joint_tau and q != 1:
            raise ValueError("mmdit_joint shares one tau between the modalities: sample it with q = 1")
        return sampling.dual(self, batch, steps, q, mode, generator, guidance)
