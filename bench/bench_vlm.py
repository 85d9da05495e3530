"""The VLM condition precomputed (`{key}.cond.npy`, condition "vlm") against run live in the loader ("vlm_live").

Prints one JSON object: bytes per sample (the stored token states against the JPEGs the live path reads
instead) and training-loader samples/s of both paths over one pass of the same dataset, with
`live_over_precomputed` (samples/s) and `cond_over_jpeg` (bytes) ratios, plus the one-off cost of the
precompute pass and the epochs after which it has paid for itself.

The VLM is a small random-weight config of a real architecture (Idefics3, SmolVLM's: a SigLIP tower,
pixel-shuffle connector and a Llama LLM 576 wide like SmolVLM-256M's, read at its middle layer), built
offline by tests/vlm_models.py; the frames are synthetic 96x96 side + wrist JPEGs as DustBench's. Both
loaders run in this process (num_workers=0) with --threads torch threads. Runs in about a minute.

    .venv/bin/python bench/bench_vlm.py [--episodes 4] [--frames 16] [--threads 1]
"""
from __future__ import annotations

import argparse
import datetime
import itertools
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from report import code_version, cpu_model, versions  # noqa: E402

EMBODIMENT = "franka_fr3_joint"
SIZE = (96, 96)
BATCH = 8
VLM = dict(text_width=576, text_layers=8, vision_width=256, vision_layers=4, image_size=224, patch=16)


def member_bytes(root: Path, suffixes: tuple[str, ...]) -> dict[str, int]:
    import tarfile

    from dustdata.shards.manifest import load_manifest

    out = dict.fromkeys(suffixes, 0)
    for s in load_manifest(root)["shards"]:
        with tarfile.open(root / s["path"]) as tar:
            for m in tar:
                for suf in suffixes:
                    if m.name.endswith("." + suf):
                        out[suf] += m.size
    return out


def loader_rate(spec, samples: int) -> float:
    from pipelines.data import make_loader

    batches = max(1, samples // BATCH)
    t = time.perf_counter()
    n = sum(len(b["keys"]) for b in itertools.islice(make_loader(spec, BATCH, num_workers=0, seed=0), batches))
    return n / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=16, help="frames per episode (2 cameras each)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as a DataLoader worker)")
    args = ap.parse_args()
    os.environ.setdefault("DUSTDATA_QUIET", "1")
    torch.set_num_threads(args.threads)

    from dustdata import stats
    from dustdata.convert import run, synthetic
    from dustdata.embed.run import embed
    from dustdata.embed.vlm import embed_condition, load_vlm
    from dustdata.shards.manifest import load_manifest
    from dustdata.shards.writer import DatasetWriter
    from pipelines.data import MixtureSpec
    from vlm_models import save_tiny_vlm

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        src = root / "src"
        with DatasetWriter(src, settings={"converter": "bench"}, max_shard_samples=args.frames * 2) as w:
            run(synthetic.sources(args.episodes), synthetic.reader(EMBODIMENT, args.frames, SIZE), w)
        stats.write(src, stats.compute(src))
        embed(src, root / "emb", embedder="tiny")
        folder = save_tiny_vlm(root / "idefics3", "idefics3", **VLM)
        params = sum(p.numel() for p in load_vlm(f"vlm:{folder}").model.parameters())
        t = time.perf_counter()
        embed_condition(root / "emb", root / "vlm", f"vlm:{folder}", batch_size=BATCH)
        precompute_s = time.perf_counter() - t
        m = load_manifest(root / "vlm")
        samples, cond = m["totals"]["samples"], m["condition"]
        sizes = member_bytes(root / "vlm", ("side.jpg", "wrist.jpg", "cond.npy"))
        jpeg = (sizes["side.jpg"] + sizes["wrist.jpg"]) / samples
        stored = sizes["cond.npy"] / samples
        before = load_manifest(root / "emb")["totals"]["bytes"] / samples
        spec = MixtureSpec.from_config([{"path": str(root / "vlm")}], vision_grid=4, condition="vlm")
        live = MixtureSpec.from_config([{"path": str(root / "vlm")}], vision_grid=4, condition="vlm_live",
                                       vlm=f"vlm:{folder}")
        loader_rate(spec, BATCH)   # warm-up: imports, page cache
        pre_rate, live_rate = loader_rate(spec, samples), loader_rate(live, samples)
    epoch_pre, epoch_live = samples / pre_rate, samples / live_rate
    print(json.dumps({
        "bench": "vlm_condition", "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "cpu": cpu_model(), "threads": args.threads, "code": code_version(),
        "versions": versions("torch", "transformers", "numpy"),
        "vlm": {"architecture": cond["architecture"], "parameters": params, "layer": cond["layer"],
                "layers": cond["layers"], "dim": cond["dim"], "image_tokens": cond["image_tokens"],
                "tokens_max": cond["tokens"], **VLM},
        "samples": samples, "frame_size": list(SIZE), "batch_size": BATCH,
        "bytes_per_sample": {"jpeg_condition_cameras": round(jpeg), "cond_npy": round(stored),
                             "dataset_before": round(before), "dataset_after": round(before + stored)},
        "cond_over_jpeg": round(stored / jpeg, 2),
        "samples_per_s": {"precomputed_loader": round(pre_rate, 1), "live_loader": round(live_rate, 2),
                          "precompute_pass": round(samples / precompute_s, 2)},
        "live_over_precomputed": round(live_rate / pre_rate, 4),
        # E epochs cost E * epoch_live live, precompute_s + E * epoch_pre precomputed (disk bandwidth aside)
        "precompute_pays_after_epochs": round(precompute_s / max(epoch_live - epoch_pre, 1e-9), 2),
    }, indent=1))


if __name__ == "__main__":
    main()
