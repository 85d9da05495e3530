"""`dustdata tower fit DATASET -o DIR`: a frozen vision tower with real features, fitted offline on the
dataset's own frames, for `dustdata embed --embedder siglip:DIR`.

Where no pretrained checkpoint can be had (no network on the training machine), the random `tiny`
tower is all `embed` has. This fits a small SigLIP-architecture vision tower (SiglipVisionModel,
16x16 patches on the frames' own size) by masked image modelling as in MAE (He et al. 2022): 75% of
the patches are dropped, the encoder sees the rest, a small decoder predicts the dropped patches'
pixels (normalized per patch), and only the encoder is kept. It is saved with `save_pretrained`
(config.json, model.safetensors, preprocessor_config.json), so `load_vision("siglip:DIR")` loads it
unchanged and the manifest's provenance records its weights hash like any checkpoint's.

Resumable: every `--ckpt-every` steps DIR/.fit/state.pt (model, decoder, optimizer, step, the frame
sampler's RNG) is written atomically; a re-run with the same arguments continues from it, and a
finished DIR is left as it is. The frames are read once (JPEG members of every camera, or the
`--cameras` given), at most `--max-frames` of them, spread evenly over the dataset.
"""
from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from dustdata.embed import EmbedError, quiet_loading

# torch loads in fit(), not with the CLI's parser (FitConfig gives its options)
FIT_DIR = ".fit"
MEAN = STD = (0.5, 0.5, 0.5)   # SigLIP's normalization, written to preprocessor_config.json


@dataclass(frozen=True)
class FitConfig:
    hidden: int = 128
    layers: int = 4
    heads: int = 4
    decoder_hidden: int = 64
    decoder_layers: int = 2
    mask_ratio: float = 0.75
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1.5e-3
    weight_decay: float = 0.05
    warmup: float = 0.05
    seed: int = 0
    max_frames: int = 20000
    ckpt_every: int = 200


def read_frames(dataset, cameras: list[str] | None, max_frames: int) -> np.ndarray:
    """uint8 [N, H, W, 3]: up to max_frames JPEG frames of the cameras, spread evenly over the shards."""
    from dustdata.samples import decode_jpeg
    from dustdata.shards.manifest import load_manifest
    from dustdata.shards.rewrite import read_samples

    root = Path(dataset)
    m = load_manifest(root)
    cams = cameras or list(m["cameras"])
    missing = [c for c in cams if c not in m["cameras"]]
    if missing or not cams:
        raise EmbedError(f"{root}: no camera {missing[0] if missing else '(none)'!r} (it has {', '.join(m['cameras'])})")
    sizes = {tuple(m["image_size"][c]) for c in cams}
    if len(sizes) > 1:
        raise EmbedError(f"{root}: cameras {', '.join(cams)} have different image sizes {sorted(sizes)}; fit one "
                         f"tower per size (--cameras)")
    total = m["totals"]["samples"] * len(cams)
    every = max(1, math.ceil(total / max_frames))
    names = {f"{c}.jpg" for c in cams}
    frames, i = [], 0
    for shard in m["shards"]:
        for key, members in read_samples(root / shard["path"], lambda k, s: s in names):
            for cam in cams:
                if i % every == 0:
                    frames.append(decode_jpeg(members[f"{cam}.jpg"]))
                i += 1
    if not frames:
        raise EmbedError(f"{root}: no frames to fit a tower on")
    return np.stack(frames)


def _pixels(frames: np.ndarray):
    import torch

    x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255
    return (x - MEAN[0]) / STD[0]


def fit(dataset, out, *, cameras: list[str] | None = None, cfg: FitConfig = FitConfig(), bar=None) -> dict:
    """Fit the tower on `dataset`'s frames and save it to `out`; returns the fit's summary."""
    import torch

    from dustdata.embed.mae import MaskedAutoencoder

    out = Path(out)
    if (out / "config.json").is_file():
        summary = out / "fit.json"
        if not summary.is_file() or json.loads(summary.read_text()).get("config") != asdict(cfg):
            raise EmbedError(f"{out}: holds a model already (fitted with other settings, or not by us); choose "
                             f"another folder")
        return json.loads(summary.read_text())
    frames = read_frames(dataset, cameras, cfg.max_frames)
    if frames.shape[1] != frames.shape[2]:
        raise EmbedError(f"{dataset}: frames are {frames.shape[1]}x{frames.shape[2]}; the tower wants square frames "
                         f"(convert with --resize NxN)")
    torch.manual_seed(cfg.seed)
    model = MaskedAutoencoder(cfg, frames.shape[1])
    decay, plain = [], []
    for n, p in model.named_parameters():   # no decay on biases, norms, positions and the mask token
        (decay if p.dim() >= 2 and "pos" not in n and "mask_token" not in n else plain).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": plain, "weight_decay": 0}],
                            lr=cfg.lr, betas=(0.9, 0.95))
    w = max(1, round(cfg.warmup * cfg.steps))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / w) * 0.5 *
                                              (1 + math.cos(math.pi * min(1.0, max(0, s - w) / max(1, cfg.steps - w)))))
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    step, losses = 0, []
    state_path = out / FIT_DIR / "state.pt"
    settings = {"dataset": str(Path(dataset).resolve()), "cameras": cameras, "config": asdict(cfg),
                "frames": int(len(frames))}
    if state_path.is_file():
        state = torch.load(state_path, weights_only=True)
        if state["settings"] != json.dumps(settings, sort_keys=True):
            raise EmbedError(f"{out}: holds an interrupted fit with other settings; re-run it the same way to resume, "
                             f"or remove {out / FIT_DIR}")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        sched.load_state_dict(state["sched"])
        gen.set_state(state["gen"])
        rng.bit_generator.state = json.loads(state["rng"])
        step, losses = int(state["step"]), list(state["losses"])
    model.train()
    while step < cfg.steps:
        batch = _pixels(frames[rng.integers(0, len(frames), cfg.batch_size)])
        loss = model.loss(batch, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        step += 1
        losses.append(loss.item())
        if bar is not None:
            bar.update(completed=step, description=f"fitting tower, loss {np.mean(losses[-20:]):.3f}")
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            state_path.parent.mkdir(parents=True, exist_ok=True)
            tmp = state_path.with_name("state.pt.tmp")
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                        "gen": gen.get_state(), "rng": json.dumps(rng.bit_generator.state), "step": step,
                        "losses": losses, "settings": json.dumps(settings, sort_keys=True)}, tmp)
            os.replace(tmp, state_path)
    summary = {**settings, "steps": step, "loss_first": float(np.mean(losses[:20])),
               "loss_last": float(np.mean(losses[-20:])), "objective": "masked image modelling (MAE), pixels "
               "normalized per patch"}
    _save(model.tower, out, summary)
    return summary


def _save(tower, out: Path, summary: dict) -> None:
    """The encoder as a Hugging Face checkpoint, written beside `out` and renamed into place."""
    tmp = out.with_name(f".{out.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    with quiet_loading():   # no "Writing model shards" bar
        tower.save_pretrained(tmp, safe_serialization=True)
    size = tower.config.image_size
    (tmp / "preprocessor_config.json").write_text(json.dumps({
        "image_processor_type": "SiglipImageProcessor", "do_resize": True, "size": {"height": size, "width": size},
        "do_normalize": True, "image_mean": list(MEAN), "image_std": list(STD), "do_rescale": True,
        "rescale_factor": 1 / 255}, indent=1) + "\n")
    (tmp / "fit.json").write_text(json.dumps(summary, indent=1) + "\n")
    out.mkdir(parents=True, exist_ok=True)
    for p in tmp.iterdir():
        os.replace(p, out / p.name)
    tmp.rmdir()
    shutil.rmtree(out / FIT_DIR, ignore_errors=True)
