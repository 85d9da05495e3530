"""The DUST model and its baselines: pure PyTorch, tensors in, tensors out.

    from dust_model import build, preset
    model = build("dust", preset("small", state_dim=8, action_dim=8, chunk=8, vision_tokens=16,
                                 vision_dim=64, cond_dim=455))
    total, parts = model.loss(batch)          # batch: the dict documented in pipelines/data.py
    out = model.sample(batch, steps=4, q=1)   # {"action", "future", "nfe", "action_updates"}
"""
from __future__ import annotations

from dust_model.baselines import DiTDecoupled, GrootDiT
from dust_model.config import MODELS, PRESETS, DustConfig, preset
from dust_model.dust import DUST


def build(name: str, cfg: DustConfig):
    """One of MODELS at config cfg."""
    if name == "dust":
        return DUST(cfg)
    if name == "mmdit_joint":
        return DUST(cfg, joint_tau=True)
    if name == "groot_dit":
        return GrootDiT(cfg)
    if name == "flare":
        return GrootDiT(cfg, align=True)
    if name == "dit_decoupled":
        return DiTDecoupled(cfg)
    raise ValueError(f"unknown model {name!r}; choose from {', '.join(MODELS)}")


def parameter_count(model) -> int:
    return sum(p.numel() for p in model.parameters())


__all__ = ["DUST", "GrootDiT", "DiTDecoupled", "DustConfig", "MODELS", "PRESETS", "preset", "build",
           "parameter_count"]
