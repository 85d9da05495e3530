"""Euler samplers. Every function returns the samples and the number of function evaluations (nfe).

`dual` (DUST and the two-modality ablations), asynchronous joint sampling (paper, section 3.3):
N_o = q N_A fine steps of 1/N_o; vision is updated at every fine step, actions at every q-th
(when the fine step index is a multiple of q, i.e. when the action level equals the global time)
with stride 1/N_A; the model always sees each modality's own current level. q = 1 is plain joint
Euler; raising N_A with q = 1 is the synchronous scaling of the appendix. Modes:
  joint        both modalities from noise (default)
  zero_vision  vision stays noise at tau_o = 0; N_A evaluations for the actions
  inverse      a given clean future (batch["future"]) held at tau_o = 1; actions denoised
  forward      a given clean action chunk (batch["action"]) held at tau_A = 1; the future predicted
`actions_only` is plain Euler on actions for the DiT baselines.

`guidance` w != 1 (either sampler) is classifier-free guidance on the instruction (Ho & Salimans 2022):
every velocity is v_free + w (v_cond - v_free), where v_free is the same model with the instruction's
condition tokens (batch["cond_text"], bool [B, N_c]) masked out, as `instruction_dropout` trained it to
act; w > 1 pushes the sample toward what the instruction changes. Two evaluations per step (nfe counts both).
"""
from __future__ import annotations

import torch

MODES = ("joint", "zero_vision", "inverse", "forward")


def _full(batch: dict, value: float) -> torch.Tensor:
    return torch.full((batch["cond"].shape[0],), float(value), device=batch["cond"].device)


def _noise(batch: dict, shape: tuple, generator) -> torch.Tensor:
    """Initial noise; `generator` a list draws each row from its own (a served batch of several clients)."""
    b, dev = batch["cond"].shape[0], batch["cond"].device
    if isinstance(generator, (list, tuple)):
        if len(generator) != b:
            raise ValueError(f"{len(generator)} generators for a batch of {b}")
        return torch.cat([torch.randn((1, *shape), generator=g, device=dev) for g in generator])
    return torch.randn((b, *shape), generator=generator, device=dev)


class Guided:
    """A model whose velocity is classifier-free guided on the instruction: v_free + w (v_cond - v_free)."""

    def __init__(self, model, weight: float, batch: dict):
        if "cond_text" not in batch:
            raise ValueError("guidance needs batch['cond_text'], the condition tokens of the instruction")
        self.model, self.weight, self.cfg = model, float(weight), model.cfg
        mask, text = batch["cond_mask"], batch["cond_text"]
        free = mask & ~text
        # a row that would be left without any condition token keeps its own (no guidance there)
        self.free_mask = torch.where(free.any(1, keepdim=True), free, mask)

    def velocity(self, batch: dict, *args):
        cond = self.model.velocity(batch, *args)
        free = self.model.velocity({**batch, "cond_mask": self.free_mask}, *args)
        return tuple(c if c is None else u + self.weight * (c - u) for c, u in zip(cond, free))


def _guided(model, batch: dict, guidance: float):
    """(the model to sample, evaluations per step)."""
    if guidance == 1:
        return model, 1
    return Guided(model, guidance, batch), 2


@torch.no_grad()
def dual(model, batch: dict, steps: int = 4, q: int = 1, mode: str = "joint", generator=None,
         guidance: float = 1.0) -> dict:
    model, per = _guided(model, batch, guidance)
    cfg = model.cfg
    if mode not in MODES:
        raise ValueError(f"unknown sampling mode {mode!r}; choose from {', '.join(MODES)}")
    if steps < 1 or q < 1:
        raise ValueError(f"steps (N_A) and q must be >= 1, got {steps} and {q}")
    a = batch["action"].float() if mode == "forward" else _noise(batch, (cfg.chunk, cfg.action_dim), generator)
    o = batch["future"].float() if mode == "inverse" else _noise(batch, (cfg.vision_tokens, cfg.vision_dim), generator)
    n_o, nfe, updates = steps * q, 0, 0
    if mode in ("zero_vision", "inverse"):
        tau_o = _full(batch, 1.0 if mode == "inverse" else 0.0)
        for i in range(steps):
            v_a, _ = model.velocity(batch, a, _full(batch, i / steps), o, tau_o)
            a, nfe, updates = a + v_a / steps, nfe + per, updates + 1
        return {"action": a, "future": o, "nfe": nfe, "action_updates": updates}
    level = 0   # the actions' current level, in units of 1/N_A
    for j in range(n_o):
        tau_a = _full(batch, 1.0 if mode == "forward" else level / steps)
        v_a, v_o = model.velocity(batch, a, tau_a, o, _full(batch, j / n_o))
        nfe += per
        o = o + v_o / n_o
        if mode == "joint" and j % q == 0:
            a, level, updates = a + v_a / steps, level + 1, updates + 1
    return {"action": a, "future": o, "nfe": nfe, "action_updates": updates}


@torch.no_grad()
def actions_only(model, batch: dict, steps: int = 4, generator=None, guidance: float = 1.0) -> dict:
    if steps < 1:
        raise ValueError(f"steps (N_A) must be >= 1, got {steps}")
    model, per = _guided(model, batch, guidance)
    cfg = model.cfg
    a = _noise(batch, (cfg.chunk, cfg.action_dim), generator)
    for i in range(steps):
        v_a, _ = model.velocity(batch, a, _full(batch, i / steps))
        a = a + v_a / steps
    return {"action": a, "future": None, "nfe": steps * per, "action_updates": steps}
