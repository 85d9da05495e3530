"""Every GPU path in one prepared script, for the day a GPU machine is at hand (under 8 minutes on one H100).

  python bench/gpu_check.py                        # CUDA: the paper-sized checks; JSON to stdout
  python bench/gpu_check.py --results bench/RESULTS.md   # and rewrite its "GPU check" section
  python bench/gpu_check.py --tiny --device cpu    # the same code paths at tiny sizes (what the tests run)

Checks, each timed on its own and recorded even when another fails (its error is the record then):
  embed     the forward of a random SigLIP-So400m-sized vision tower (1152 wide, 27 layers, patch 14 at
            384 px) in bf16 autocast: images/s at batch 32.
  train     one DUST and one groot_dit train step of the `paper` preset (fwd + bwd + AdamW) in bf16
            autocast, eager and torch.compile: ms per step (median), first compiled call, peak memory.
  latency   the paper preset's 4-step action sample at batch 1, eager and compiled (goal <= 15 ms on an
            H100; GR00T N1.5's action head: 4 x 6.18 ms).
  ddp       one DistributedDataParallel train step over a 1-process nccl group (gloo on CPU).
  vlm       the VLM condition's forward (dustdata/embed/vlm.py: Idefics3, SmolVLM's architecture, random
            weights, ~0.4 B parameters) over two frames and an instruction: conditions/s.
Nothing is downloaded: every model is built from a config with random weights.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
import statistics
import sys
import tempfile
import time
import traceback
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from bench_model import batch_for  # noqa: E402
from report import code_version, cpu_model, versions  # noqa: E402

from dust_model import build, parameter_count, preset  # noqa: E402
from pipelines.train import LossModule  # noqa: E402

MARK_BEGIN, MARK_END = "<!-- gpu_check:begin -->", "<!-- gpu_check:end -->"
SIZES = {   # what each check builds: the paper's sizes, and tiny ones for CPU tests
    "full": {"preset": "paper", "cond_tokens": 96, "train_batch": 16, "embed_batch": 32, "reps": 10,
             "tower": dict(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16,
                           image_size=384, patch_size=14),
             "vlm": dict(text_width=1024, text_layers=16, vision_width=768, vision_layers=12, image_size=384, patch=16)},
    "tiny": {"preset": "tiny", "cond_tokens": 8, "train_batch": 4, "embed_batch": 4, "reps": 3,
             "tower": dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                           image_size=32, patch_size=8),
             "vlm": {}},
}


class Clock:
    def __init__(self, device: torch.device):
        self.device = device

    def sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def median_ms(self, fn, reps: int, warmup: int = 2) -> float:
        for _ in range(warmup):
            fn()
        self.sync()
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            fn()
            self.sync()
            times.append(time.perf_counter() - t)
        return 1e3 * statistics.median(times)

    def first_call_s(self, fn) -> float:
        t = time.perf_counter()
        fn()
        self.sync()
        return time.perf_counter() - t


def autocast(device: torch.device):
    return torch.autocast(device.type, torch.bfloat16) if device.type == "cuda" else contextlib.nullcontext()


def peak_gib(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2 ** 30 if device.type == "cuda" else None


def reset_peak(device: torch.device):
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def check_embed(size: dict, device: torch.device, clock: Clock) -> dict:
    from transformers import SiglipVisionConfig, SiglipVisionModel

    torch.manual_seed(0)
    cfg = SiglipVisionConfig(**size["tower"])
    model = SiglipVisionModel(cfg).to(device).eval()
    b = size["embed_batch"]
    pixels = torch.randn(b, 3, cfg.image_size, cfg.image_size, device=device)

    def forward():
        with torch.inference_mode(), autocast(device):
            model(pixel_values=pixels)
    ms = clock.median_ms(forward, size["reps"])
    return {"params": sum(p.numel() for p in model.parameters()), "batch": b, "image_size": cfg.image_size,
            "ms_per_batch": ms, "images_per_s": b / (ms / 1e3), "peak_gib": peak_gib(device)}


def _train_step(loss_module, opt, batch, device):
    with autocast(device):
        total, _ = loss_module(batch, None)
    total.backward()
    opt.step()
    opt.zero_grad(set_to_none=True)
    return total.detach()


def check_train(size: dict, device: torch.device, clock: Clock) -> dict:
    cfg, out = preset(size["preset"]), {}
    batch = {k: v.to(device) for k, v in batch_for(cfg, size["train_batch"], size["cond_tokens"]).items()}
    for name in ("dust", "groot_dit"):
        row = {}
        for compiled in (False, True) if size["compile"] else (False,):
            reset_peak(device)
            torch.manual_seed(0)
            model = build(name, cfg).to(device)
            opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
            step = LossModule(model)   # what the trainer steps (and compiles with `compile = true`)
            if compiled:
                step = torch.compile(step)
            key = "compile" if compiled else "eager"
            def one(step=step, opt=opt):
                _train_step(step, opt, batch, device)
            row[f"{key}_first_call_s"] = clock.first_call_s(one)
            row[f"{key}_ms"] = clock.median_ms(one, size["reps"], 1)
            row[f"{key}_peak_gib"] = peak_gib(device)
            row["params"] = parameter_count(model)
            del model, opt, step, one
        if size["compile"]:
            row["compile_speedup"] = row["eager_ms"] / row["compile_ms"]
        out[name] = row
    out["batch"] = size["train_batch"]
    out["ratio_dust_over_groot_eager"] = out["dust"]["eager_ms"] / out["groot_dit"]["eager_ms"]
    return out


def check_latency(size: dict, device: torch.device, clock: Clock) -> dict:
    cfg, out = preset(size["preset"]), {}
    batch = {k: v.to(device) for k, v in batch_for(cfg, 1, size["cond_tokens"]).items()}
    for name in ("dust", "groot_dit"):
        torch.manual_seed(0)
        model = build(name, cfg).to(device).eval()

        def sample(model=model):
            with torch.inference_mode(), autocast(device):
                model.sample(batch, steps=4)
        row = {"eager_ms": clock.median_ms(sample, 2 * size["reps"])}
        if size["compile"]:
            model.velocity = torch.compile(model.velocity, dynamic=False)
            row["compile_first_call_s"] = clock.first_call_s(sample)
            row["compile_ms"] = clock.median_ms(sample, 2 * size["reps"])
        out[name] = row
        del model
    out["goal_ms"] = 15.0
    key = "compile_ms" if size["compile"] else "eager_ms"
    out[f"ratio_dust_over_groot_{key[:-3]}"] = out["dust"][key] / out["groot_dit"][key]
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def check_ddp(size: dict, device: torch.device, clock: Clock) -> dict:
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    backend = "nccl" if device.type == "cuda" else "gloo"
    dist.init_process_group(backend, init_method=f"tcp://127.0.0.1:{_free_port()}", rank=0, world_size=1)
    try:
        cfg = preset("small" if size["preset"] == "paper" else "tiny")
        torch.manual_seed(0)
        model = build("dust", cfg).to(device)
        ddp = DistributedDataParallel(LossModule(model),
                                      device_ids=[device.index or 0] if device.type == "cuda" else None)
        opt = torch.optim.AdamW(ddp.parameters(), lr=1e-4)
        batch = {k: v.to(device) for k, v in batch_for(cfg, size["train_batch"], 16).items()}
        before = [p.detach().clone() for p in model.parameters()]
        losses = []
        ms = clock.median_ms(lambda: losses.append(float(_train_step(ddp, opt, batch, device))), size["reps"])
        moved = any(not torch.equal(a, b) for a, b in zip(before, model.parameters()))
        return {"backend": backend, "world_size": dist.get_world_size(), "width": cfg.width, "ms": ms,
                "ok": bool(moved and all(map(lambda x: x == x, losses)))}
    finally:
        dist.destroy_process_group()


def check_vlm(size: dict, device: torch.device, clock: Clock) -> dict:
    sys.path.insert(0, str(REPO / "tests"))
    from vlm_models import save_tiny_vlm   # random weights, built offline

    from dustdata.embed.vlm import load_vlm

    with tempfile.TemporaryDirectory() as tmp:
        folder = save_tiny_vlm(Path(tmp) / "idefics3", "idefics3", **size["vlm"])
        model = load_vlm(f"vlm:{folder}", device=str(device), batch_size=size["embed_batch"])
        rng = torch.Generator().manual_seed(0)
        side = (torch.rand(96, 96, 3, generator=rng) * 255).to(torch.uint8).numpy()
        obs = [([side, side[::-1].copy()], "put the red cube in the bowl")] * size["embed_batch"]
        tokens = model.embed(obs[:1])["tokens"].shape[1]
        ms = clock.median_ms(lambda: model.embed(obs), size["reps"])
        return {"architecture": model.architecture, "params": sum(p.numel() for p in model.model.parameters()),
                "layer": model.layer, "dim": model.dim, "tokens": int(tokens), "batch": len(obs),
                "ms_per_batch": ms, "conditions_per_s": len(obs) / (ms / 1e3)}


CHECKS = {"embed": check_embed, "train": check_train, "latency": check_latency, "ddp": check_ddp, "vlm": check_vlm}


def lines(result: dict) -> list[str]:
    """One line per check for bench/RESULTS.md."""
    r, out = result["checks"], [f"- Run {result['date']} on {result['device']} (torch {result['torch']}, "
                                 f"code {result['code']['commit'][:7]}), sizes `{result['sizes']}`:"]

    def ok(name):
        return name in r and "error" not in r[name]
    if ok("embed"):
        e = r["embed"]
        out.append(f"  - embed: SigLIP-So400m-sized random tower ({e['params'] / 1e6:.0f} M params, {e['image_size']} px), "
                   f"bf16, batch {e['batch']}: **{e['images_per_s']:.0f} images/s** ({e['images_per_s'] * 3600:.3g} per hour)")
    if ok("train"):
        t = r["train"]
        for n in ("dust", "groot_dit"):
            x = t[n]
            comp = (f", compile {x['compile_ms']:.1f} ms ({x['compile_speedup']:.2f}x; first call "
                    f"{x['compile_first_call_s']:.0f} s)" if "compile_ms" in x else "")
            out.append(f"  - train step {n} ({x['params'] / 1e6:.0f} M params, batch {t['batch']}, bf16): eager "
                       f"{x['eager_ms']:.1f} ms{comp}, peak {x['eager_peak_gib'] or 0:.1f} GiB")
    if ok("latency"):
        la = r["latency"]
        def ms(n):
            x = la[n]
            return f"{x['eager_ms']:.1f} ms eager" + (f" / {x['compile_ms']:.1f} ms compiled" if "compile_ms" in x else "")
        out.append(f"  - 4-step action latency, batch 1: dust {ms('dust')}; groot_dit {ms('groot_dit')} "
                   f"(goal <= {la['goal_ms']:.0f} ms)")
    if ok("ddp"):
        out.append(f"  - DDP ({r['ddp']['backend']}, world 1): {r['ddp']['ms']:.1f} ms per step, ok = {r['ddp']['ok']}")
    if ok("vlm"):
        v = r["vlm"]
        out.append(f"  - VLM condition ({v['architecture']}, random {v['params'] / 1e6:.0f} M params, layer {v['layer']}, "
                   f"{v['tokens']} tokens of {v['dim']}): {v['conditions_per_s']:.1f} conditions/s at batch {v['batch']}")
    for name, v in r.items():
        if "error" in v:
            out.append(f"  - {name}: **failed**: {v['error']}")
    return out


def write_results(path: Path, result: dict) -> None:
    text = path.read_text() if path.exists() else ""
    block = "\n".join([MARK_BEGIN, *lines(result), MARK_END])
    if MARK_BEGIN in text and MARK_END in text:
        head, rest = text.split(MARK_BEGIN, 1)
        text = head + block + rest.split(MARK_END, 1)[1]
    else:
        text = text.rstrip() + "\n\n## GPU check (`bench/gpu_check.py`)\n\n" + block + "\n"
    path.write_text(text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda")
    p.add_argument("--tiny", action="store_true", help="tiny sizes (CPU tests); the figures then mean nothing")
    p.add_argument("--checks", default=",".join(CHECKS))
    p.add_argument("--no-compile", action="store_true",
                   help="skip the torch.compile variants (inductor on a 2-core CPU takes minutes)")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    p.add_argument("--results", type=Path, default=None, help="rewrite this markdown file's GPU check section")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("gpu_check: CUDA is not available here (use --tiny --device cpu to exercise the code paths)",
              file=sys.stderr)
        return 2
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
    size = {**SIZES["tiny" if args.tiny else "full"], "compile": not args.no_compile}
    clock = Clock(device)
    result = {"bench": "gpu_check", "date": time.strftime("%Y-%m-%d %H:%M"), "sizes": "tiny" if args.tiny else "full",
              "device": torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_model(),
              "torch": torch.__version__, "code": code_version(), "versions": versions("transformers"), "checks": {}}
    t_all = time.perf_counter()
    for name in [c for c in args.checks.split(",") if c]:
        t0 = time.perf_counter()
        try:
            result["checks"][name] = CHECKS[name](size, device, clock)
        except Exception as exc:   # recorded, and the next check still runs
            result["checks"][name] = {"error": f"{type(exc).__name__}: {exc}".splitlines()[0][:300],
                                      "traceback": traceback.format_exc()[-2000:]}
        result["checks"][name]["wall_s"] = time.perf_counter() - t0
        reset_peak(device)
        print(f"gpu_check: {name} done in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    result["wall_s"] = time.perf_counter() - t_all
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    if args.results:
        write_results(args.results, result)
    failed = [n for n, v in result["checks"].items() if "error" in v]
    return 1 if failed else 0


if __name__ == "__main__":
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    sys.exit(main())
