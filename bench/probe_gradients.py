"""Which loss moves which weights? The gradient of each part of a DUST run's loss, per parameter group.

  python bench/probe_gradients.py RUN [--checkpoint CKPT] [--batches 8] [--seed 123]

A joint run's loss is L_A + lambda_WM L_WM (+ arch.cond_aux's regression). The action stream and the
vision stream have their own weights, but they meet in joint attention, and both read the condition
(the frame encoder, the condition encoder, the cross-attention's shared key/value projection); so the
world-model loss also moves weights the policy uses. This re-reads the run's own mixture (run.json), and
at one checkpoint (the run's last, or --checkpoint, or `init`: the run's config freshly initialized with
its seed) splits the loss into parts, the action loss, the world-model loss of each embodiment's rows
(its share of L_WM as the trainer sums it: the parts add up to lambda_WM L_WM) and the regression, each
scaled as in training. For each part and each parameter group it prints the gradient's norm, and for
each group the cosine between the action loss's gradient and each other part's (averaged over batches
with a fixed generator: the same tau and noise draws for every checkpoint). JSON out.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

GROUPS = ("condition", "action_stream", "vision_stream", "cond_aux")


def group_of(name: str) -> str:
    """The parameter group of a DUST parameter name (dust_model/dust.py, blocks.py, encoders.py)."""
    if name.startswith("enc.cond_aux"):
        return "cond_aux"
    if name.startswith(("enc.cond.", "enc.frames", "enc.cond_film", "enc.cond_query")):
        return "condition"
    if name.startswith(("enc.state", "enc.action", "enc.t_action", "action_dit", "action_final")):
        return "action_stream"
    if name.startswith(("enc.vision", "enc.t_vision", "vision_dit", "vision_final")):
        return "vision_stream"
    if name.startswith("mmdit."):
        parts = name.split(".")
        # per-stream weights carry the stream's index (0 actions, 1 vision); the cross-attention's kv is shared
        for i, p in enumerate(parts[2:], 2):
            if p.isdigit() and parts[i - 1] in ("proj", "mod", "ff"):
                return "action_stream" if p == "0" else "vision_stream"
        return "condition"
    raise ValueError(f"no group for parameter {name}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="a run folder written by `dustdata train` (model dust)")
    p.add_argument("--checkpoint", default=None, help="a checkpoint folder, or `init` (default: the run's last)")
    p.add_argument("--batches", type=int, default=8)
    p.add_argument("--seed", type=int, default=123, help="of the loader and of the tau/noise draws")
    args = p.parse_args()
    sys.path.insert(0, str(REPO))
    sys.path.insert(0, str(REPO / "bench"))
    import torch

    from dust_model import DustConfig, build, flow
    from pipelines import checkpoint
    from pipelines.config import load as load_config
    from pipelines.data import make_loader
    from pipelines.train import mixture_spec
    from report import cpu_model

    torch.set_num_threads(2)
    run_json = json.loads((args.run / "run.json").read_text())
    cfg = load_config(base=run_json["config"])
    spec = mixture_spec(cfg, cfg.data)
    names = {e["id"]: n for n, e in spec.info()["embodiments"].items()}
    ckpt = checkpoint.resolve(args.run) if args.checkpoint in (None, "init") else Path(args.checkpoint)
    meta = checkpoint.load_meta(ckpt)
    if meta["model"] != "dust":
        raise SystemExit(f"{args.run}: model {meta['model']}; this probe reads DUST's two streams")
    mcfg = DustConfig.from_dict(meta["model_config"])
    torch.manual_seed(cfg.seed)
    model = build(meta["model"], mcfg)
    if args.checkpoint != "init":
        model.load_state_dict(checkpoint.load_weights(ckpt))
    model.train()
    params = [(n, q) for n, q in model.named_parameters() if q.requires_grad]
    groups = [group_of(n) for n, _ in params]

    gen = torch.Generator().manual_seed(args.seed)
    loader = make_loader(spec, cfg.batch_size, num_workers=0, seed=args.seed)
    norms: dict[str, dict[str, list[float]]] = {}
    cosines: dict[str, dict[str, list[float]]] = {}
    losses: dict[str, list[float]] = {}
    for _, batch in zip(range(args.batches), loader):
        batch = {k: v for k, v in batch.items() if k != "keys"}
        action, future = batch["action"], batch["future"]
        b = action.shape[0]
        tau_a, tau_o = flow.sample_tau(b, mcfg.beta_s, gen), flow.sample_tau(b, mcfg.beta_s, gen)
        tau_a = torch.where(flow.has_action(batch), tau_a, torch.zeros_like(tau_a))
        tau_o = torch.where(batch["future_mask"], tau_o, torch.zeros_like(tau_o))
        eps_a, eps_o = flow.randn_like(action, gen), flow.randn_like(future, gen)
        v_a, v_o = model.velocity(batch, flow.noised(action, tau_a, eps_a), tau_a, flow.noised(future, tau_o, eps_o), tau_o)
        parts = {"action": flow.action_mse(v_a, action - eps_a, batch["action_mask"])}
        # L_WM = sum over rows of a row's squared error / (rows with a future x elements per row): split by embodiment
        per_row = ((v_o.float() - (future - eps_o).float()) ** 2).flatten(1).mean(1)
        fm = batch["future_mask"].float()
        for eid in batch["embodiment"].unique().tolist():
            rows = (batch["embodiment"] == eid).float() * fm
            if rows.sum() > 0:
                parts[f"wm_{names[eid]}"] = mcfg.lambda_wm * (per_row * rows).sum() / fm.sum().clamp(min=1)
        if model.enc._cond_aux is not None:
            parts["cond_bc"] = model.enc.cond_aux_weight * model.enc._cond_aux
            model.enc._cond_aux = None
        model.enc._aux = None
        grads = {}
        for name, loss in parts.items():
            losses.setdefault(name, []).append(float(loss.detach()))
            g = torch.autograd.grad(loss, [q for _, q in params], retain_graph=True, allow_unused=True)
            grads[name] = {grp: torch.cat([(x if x is not None else torch.zeros_like(q)).flatten()
                                           for x, q, gg in zip(g, (q for _, q in params), groups) if gg == grp])
                           for grp in GROUPS}
        for name, by_group in grads.items():
            for grp, vec in by_group.items():
                norms.setdefault(name, {}).setdefault(grp, []).append(float(vec.norm()))
                if name != "action":
                    a = grads["action"][grp]
                    if a.norm() > 0 and vec.norm() > 0:
                        cos = float(torch.nn.functional.cosine_similarity(a, vec, dim=0))
                        cosines.setdefault(name, {}).setdefault(grp, []).append(cos)

    def mean(xs):
        return round(sum(xs) / len(xs), 4)

    out = {"bench": "probe_gradients", "cpu": cpu_model(), "run": str(args.run), "checkpoint":
           "init" if args.checkpoint == "init" else ckpt.name, "batches": args.batches, "lambda_wm": mcfg.lambda_wm,
           "loss": {k: mean(v) for k, v in losses.items()},
           "grad_norm": {k: {g: mean(v) for g, v in d.items()} for k, d in norms.items()},
           "cosine_with_action": {k: {g: mean(v) for g, v in d.items()} for k, d in cosines.items()}}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
