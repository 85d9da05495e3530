"""DUST vs the GR00T-style DiT at the same width and depth: train step time and 4-step inference latency.

  python bench/bench_model.py [--quick] [--skip-paper] [--no-compile]

1. Train step (forward + backward + AdamW, batch 32) of `dust` and `groot_dit`, `small` preset, on
   DustBench-shaped inputs (k = 8, 16 future tokens, 64 condition tokens). Goal: DUST <= 1.3x.
2. 4-step action inference latency, batch 1, `small` and `paper` presets, eager and torch.compile
   (inductor on CPU). Goals: DUST <= 1.3x groot_dit; compile >= 1.3x faster than eager.
3. What the training step's two CPU fixes buy (`dust`, `small`, batch 32, one embodiment and three mixed):
   the per-embodiment layers as GR00T's per-sample weight gather against one matmul per embodiment present
   (dust_model/blocks.py), and AdamW's per-parameter loop against its fused kernel (pipelines/train.py);
   the old and new step alternate, and the ratio old / new is reported.
Runs alternate between the two models so that drifts of the machine hit both; medians are reported.
Prints one JSON object.
"""
from __future__ import annotations

import argparse
import gc
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from report import code_version, cpu_model, versions  # noqa: E402

from dust_model import build, parameter_count, preset  # noqa: E402

SMALL_DIMS = dict(state_dim=32, action_dim=32, chunk=8, vision_tokens=16, vision_dim=64, cond_dim=64 + 384 + 4)
COND_TOKENS = {"small": 64, "paper": 96}


def batch_for(cfg, b: int, n_cond: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"cond": torch.randn(b, n_cond, cfg.cond_dim, generator=g), "cond_mask": torch.ones(b, n_cond, dtype=torch.bool),
            "state": torch.randn(b, cfg.state_dim, generator=g), "state_mask": torch.ones(b, cfg.state_dim, dtype=torch.bool),
            "action": torch.randn(b, cfg.chunk, cfg.action_dim, generator=g),
            "action_mask": torch.ones(b, cfg.chunk, cfg.action_dim, dtype=torch.bool),
            "future": torch.randn(b, cfg.vision_tokens, cfg.vision_dim, generator=g),
            "future_mask": torch.ones(b, dtype=torch.bool), "embodiment": torch.full((b,), 5)}


def train_steps(names, cfg, reps: int) -> dict:
    models = {}
    for n in names:
        torch.manual_seed(0)
        m = build(n, cfg)
        models[n] = (m, torch.optim.AdamW(m.parameters(), lr=1e-4))
    batch = batch_for(cfg, 32, COND_TOKENS["small"])

    def one(n):
        m, opt = models[n]
        t = time.perf_counter()
        total, _ = m.loss(batch)
        total.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        return time.perf_counter() - t

    for n in names:   # warm-up
        one(n), one(n)
    times = {n: [] for n in names}
    for _ in range(reps):
        for n in names:
            times[n].append(one(n))
    return {n: statistics.median(t) for n, t in times.items()} | {"params": {n: parameter_count(models[n][0]) for n in names}}


def gathered(self, x: torch.Tensor, cat: torch.Tensor) -> torch.Tensor:
    """CategorySpecificLinear as GR00T writes it (and this repo did before): a [B, d_in, d_out] weight per sample."""
    squeeze = x.dim() == 2
    x = x[:, None] if squeeze else x
    out = torch.bmm(x, self.weight[cat]) + self.bias[cat][:, None]
    return out[:, 0] if squeeze else out


def step_fixes(cfg, reps: int) -> dict:
    from dust_model.blocks import CategorySpecificLinear

    grouped = CategorySpecificLinear.forward
    out = {}
    for label, cats in (("one_embodiment", torch.full((32,), 5)), ("three_embodiments", torch.arange(32) % 3 + 4)):
        batch = dict(batch_for(cfg, 32, COND_TOKENS["small"]), embodiment=cats)
        arms = {}
        for arm, fused in (("old", False), ("new", True)):
            torch.manual_seed(0)
            m = build("dust", cfg)
            arms[arm] = (m, torch.optim.AdamW(m.parameters(), lr=1e-4, fused=fused), gathered if arm == "old" else grouped)

        def one(arm):
            m, opt, forward = arms[arm]
            CategorySpecificLinear.forward = forward
            try:
                t = time.perf_counter()
                total, _ = m.loss(batch, torch.Generator().manual_seed(0))
                total.backward()
                opt.step()
                opt.zero_grad(set_to_none=True)
                return time.perf_counter() - t, float(total.detach())
            finally:
                CategorySpecificLinear.forward = grouped

        for arm in arms:   # warm-up
            one(arm), one(arm)
        times, losses = {a: [] for a in arms}, {a: [] for a in arms}
        for _ in range(reps):
            for arm in arms:
                dt, loss = one(arm)
                times[arm].append(dt), losses[arm].append(loss)
        old, new = statistics.median(times["old"]), statistics.median(times["new"])
        out[label] = {"old_s": old, "new_s": new, "ratio_old_over_new": old / new,
                      "max_loss_difference": max(abs(a - b) for a, b in zip(losses["old"], losses["new"]))}
    return out


def latency(names, cfg, n_cond: int, reps: int, compiled: bool) -> dict:
    out = {}
    models = {}
    for n in names:
        torch.manual_seed(0)
        m = build(n, cfg).eval()
        if compiled:
            m.velocity = torch.compile(m.velocity, dynamic=False)
        models[n] = m
    batch = batch_for(cfg, 1, n_cond)
    warm = {}
    for n, m in models.items():
        t = time.perf_counter()
        with torch.inference_mode():
            m.sample(batch, steps=4)
        warm[n] = time.perf_counter() - t   # the first call includes compilation
        with torch.inference_mode():
            m.sample(batch, steps=4)
    times = {n: [] for n in names}
    for _ in range(reps):
        for n, m in models.items():
            t = time.perf_counter()
            with torch.inference_mode():
                m.sample(batch, steps=4)
            times[n].append(time.perf_counter() - t)
    for n in names:
        out[n] = {"ms": 1e3 * statistics.median(times[n]), "first_call_s": warm[n]}
    del models
    gc.collect()
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run)")
    p.add_argument("--skip-paper", action="store_true", help="skip the paper preset (1.9B parameters, ~8 GB)")
    p.add_argument("--no-compile", action="store_true")
    args = p.parse_args()
    names = ["dust", "groot_dit"]
    reps = 3 if args.quick else 10
    small = preset("small", **SMALL_DIMS)
    result = {"bench": "model", "cpu": cpu_model(), "threads": torch.get_num_threads(),
              "versions": versions("torch"), "code": code_version()}
    tr = train_steps(names, small, reps)
    result["train_step_small_b32"] = {"dust_s": tr["dust"], "groot_dit_s": tr["groot_dit"],
                                      "ratio_dust_over_groot": tr["dust"] / tr["groot_dit"], "goal": "<= 1.3",
                                      "params": tr["params"]}
    result["train_step_fixes_small_b32"] = step_fixes(small, reps)
    result["latency_4step_b1"] = {}
    for name, cfg in [("small", small)] + ([] if args.skip_paper else [("paper", preset("paper"))]):
        modes = ["eager"] + ([] if args.no_compile else ["compile"])
        row = {}
        for mode in modes:
            r = 3 if name == "paper" else reps
            try:
                row[mode] = latency(names, cfg, COND_TOKENS[name], r, mode == "compile")
            except Exception as exc:  # inductor may be unavailable; record why instead of a number
                row[mode] = {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"}
                continue
            row[mode]["ratio_dust_over_groot"] = row[mode]["dust"]["ms"] / row[mode]["groot_dit"]["ms"]
        if "compile" in row and "error" not in row["compile"]:
            row["compile_speedup"] = {n: row["eager"][n]["ms"] / row["compile"][n]["ms"] for n in names}
        result["latency_4step_b1"][name] = row
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
