"""Flow matching: the timestep distribution, noising, and the masked per-modality losses.

tau = 1 is data and tau = 0 is noise: x_tau = tau x + (1 - tau) eps, velocity target x - eps.
tau ~ (s - Beta(1.5, 1))/s with s = 0.999 (pi0 / GR00T), drawn independently for actions and the
future embedding (DUST's decoupled noise) or once for both (`joint`, the ablation). A sample
without actions (action-free video) keeps its action tokens at pure noise, tau_A = 0, and gets no
action loss; a sample without a future embedding keeps the vision tokens at noise, tau_o = 0,
and gets no world-model loss.
"""
from __future__ import annotations

import torch


def sample_tau(n: int, s: float = 0.999, generator: torch.Generator | None = None, device=None) -> torch.Tensor:
    # Beta(1.5, 1) has CDF x^1.5, so U^(1/1.5) samples it exactly and honours the generator.
    u = torch.rand(n, generator=generator, device=device) ** (1 / 1.5)
    return (s - u) / s


def noised(x: torch.Tensor, tau: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    t = tau.view(-1, *([1] * (x.dim() - 1))).to(x.dtype)
    return t * x + (1 - t) * eps


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
               weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared error over the True elements of mask (broadcast to pred); 0 when there are none. With
    `weight` [B], a per-sample weighted mean (the batch's keyframe weights)."""
    mask = mask.expand_as(pred).float()   # float32 sums, also under bf16 autocast
    if weight is not None:
        mask = mask * weight.float().view(-1, *[1] * (pred.dim() - 1))
        return ((pred.float() - target.float()) ** 2 * mask).sum() / mask.sum().clamp(min=1e-6)
    return ((pred.float() - target.float()) ** 2 * mask).sum() / mask.sum().clamp(min=1)


def action_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
               weight: torch.Tensor | None = None) -> torch.Tensor:
    """masked_mse of action chunks [B, k, d] with each sample's elements weighted by 1 / its number of real
    action dims: a sample counts by its real chunk steps, whatever its embodiment's action width, so a mixture's
    weights are each embodiment's share of the loss. (A mean over elements gives a sample of a 30-dim human hand
    7.5 times the weight of a 4-dim arm's; within one embodiment the two are the same.) `weight` [B] as masked_mse's."""
    mask = mask.expand_as(pred)
    per = 1 / mask.any(1).sum(-1).clamp(min=1).float()   # [B]
    return masked_mse(pred, target, mask, per if weight is None else per * weight.float())


def has_action(batch: dict) -> torch.Tensor:
    return batch["action_mask"].flatten(1).any(1)


def randn_like(x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    return torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)


def dual_loss(model, batch: dict, joint: bool = False, lambda_wm: float = 1.0, s: float = 0.999,
              generator: torch.Generator | None = None):
    """L = L_A + lambda_WM L_WM for a model with `velocity(...) -> (v_action, v_vision)`."""
    action, future = batch["action"], batch["future"]
    b, dev = action.shape[0], action.device
    tau_a = sample_tau(b, s, generator, dev)
    tau_o = tau_a.clone() if joint else sample_tau(b, s, generator, dev)
    tau_a = torch.where(has_action(batch), tau_a, torch.zeros_like(tau_a))
    tau_o = torch.where(batch["future_mask"], tau_o, torch.zeros_like(tau_o))
    eps_a, eps_o = randn_like(action, generator), randn_like(future, generator)
    v_a, v_o = model.velocity(batch, noised(action, tau_a, eps_a), tau_a, noised(future, tau_o, eps_o), tau_o)
    l_a = action_mse(v_a, action - eps_a, batch["action_mask"], batch.get("weight"))
    l_wm = masked_mse(v_o, future - eps_o, batch["future_mask"][:, None, None])
    return l_a + lambda_wm * l_wm, {"action": l_a.detach(), "wm": l_wm.detach()}


def action_loss(model, batch: dict, s: float = 0.999, generator: torch.Generator | None = None):
    """Flow matching on actions only, for models with `velocity(...) -> (v_action, extras)` (the DiT baselines)."""
    action = batch["action"]
    tau = sample_tau(action.shape[0], s, generator, action.device)
    tau = torch.where(has_action(batch), tau, torch.zeros_like(tau))
    eps = randn_like(action, generator)
    v_a, extras = model.velocity(batch, noised(action, tau, eps), tau)
    return action_mse(v_a, action - eps, batch["action_mask"], batch.get("weight")), extras
