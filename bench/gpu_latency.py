"""GPU check, prepared to run in one short call on a lent machine: the `paper` preset's 4-step latency.

  python bench/gpu_latency.py            # CUDA required; prints one JSON object

For `dust` and `groot_dit` at the paper preset (12 MMDiT + 4 DiT, 1536 = 32 x 48, batch 1, 96
condition tokens): bf16 autocast eager and torch.compile latency of a 4-step action sample (the
head alone, no backbone), and a bf16 train step at batch 32 as a check of the CUDA path. Goal for
the head: <= 15 ms on an H100 (GR00T N1.5's action head: 4 x 6.18 ms; the paper: ~40 Hz full model
on an RTX 5090).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_model import batch_for  # noqa: E402

from dust_model import build, parameter_count, preset  # noqa: E402


def timed(fn, reps: int) -> float:
    for _ in range(3):
        fn()
    torch.cuda.synchronize()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    return 1e3 * sorted(times)[len(times) // 2]


def main() -> None:
    if not torch.cuda.is_available():
        raise SystemExit("gpu_latency: CUDA is not available")
    cfg, out = preset("paper"), {"device": torch.cuda.get_device_name(), "torch": torch.__version__}
    for name in ("dust", "groot_dit"):
        torch.manual_seed(0)
        model = build(name, cfg).cuda().eval()
        batch = {k: v.cuda() for k, v in batch_for(cfg, 1, 96).items()}
        row = {"params": parameter_count(model)}

        def sample(model=model, batch=batch):
            with torch.inference_mode(), torch.autocast("cuda", torch.bfloat16):
                model.sample(batch, steps=4)
        row["eager_bf16_ms"] = timed(sample, 20)
        model.velocity = torch.compile(model.velocity, mode="max-autotune-no-cudagraphs", dynamic=False)
        t = time.perf_counter()
        sample()
        row["compile_first_call_s"] = time.perf_counter() - t
        row["compile_bf16_ms"] = timed(sample, 20)
        del model
        torch.manual_seed(0)
        model = build(name, cfg).cuda()
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        big = {k: v.cuda() for k, v in batch_for(cfg, 32, 96).items()}

        def train(model=model, opt=opt, big=big):
            with torch.autocast("cuda", torch.bfloat16):
                total, _ = model.loss(big)
            total.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
        row["train_step_b32_bf16_ms"] = timed(train, 5)
        row["max_memory_gib"] = torch.cuda.max_memory_allocated() / 2 ** 30
        out[name] = row
        del model, opt
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
    out["ratio_dust_over_groot_compile"] = out["dust"]["compile_bf16_ms"] / out["groot_dit"]["compile_bf16_ms"]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
