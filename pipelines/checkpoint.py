"""Checkpoints: plain files in one folder per step, written atomically, the last K kept.

    RUN/ckpt-0000200/model.safetensors   weights (safetensors: never a pickle)
                     ema.safetensors     EMA weights, when the run keeps an EMA
                     train_state.pt      optimizer, scheduler, RNG and data position (torch.load weights_only)
                     meta.json           step, model name and config, normalizer, condition layout, embodiments seen

A checkpoint is written as `ckpt-XXXXXXX.tmp/`, fsynced and renamed, so a folder named `ckpt-*` is whole.
"""
from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from dustdata.shards.files import fsync_dir

PATTERN = re.compile(r"^ckpt-(\d{7})$")


class CheckpointError(ValueError):
    """A checkpoint is missing, incomplete or does not fit the model; one line naming the folder."""


def name(step: int) -> str:
    return f"ckpt-{step:07d}"


def checkpoints(run: Path) -> list[Path]:
    return sorted(p for p in Path(run).glob("ckpt-*") if p.is_dir() and PATTERN.match(p.name))


def resolve(path: str | Path) -> Path:
    """A checkpoint folder, or a run folder's latest checkpoint."""
    path = Path(path)
    if PATTERN.match(path.name) and (path / "meta.json").is_file():
        return path
    found = checkpoints(path)
    if not found:
        raise CheckpointError(f"{path}: no checkpoint (ckpt-XXXXXXX/ with meta.json) in this folder")
    return found[-1]


def save(run: Path, step: int, model: torch.nn.Module, meta: dict, train_state: dict,
         ema: dict[str, torch.Tensor] | None = None, keep: int = 3) -> Path:
    run = Path(run)
    final, tmp = run / name(step), run / (name(step) + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file({k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}, tmp / "model.safetensors")
    if ema is not None:
        save_file({k: v.detach().contiguous().cpu() for k, v in ema.items()}, tmp / "ema.safetensors")
    torch.save(train_state, tmp / "train_state.pt")
    (tmp / "meta.json").write_text(json.dumps(dict(meta, step=step), indent=1, sort_keys=True, default=str))
    for f in tmp.iterdir():
        with open(f, "rb+") as fh:
            os.fsync(fh.fileno())
    fsync_dir(tmp)
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    fsync_dir(run)
    for old in checkpoints(run)[:-keep]:
        shutil.rmtree(old)
    return final


def load_meta(ckpt: Path) -> dict:
    try:
        return json.loads((Path(ckpt) / "meta.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{ckpt}: unreadable meta.json ({exc})") from None


def load_weights(ckpt: Path, ema: bool = False) -> dict[str, torch.Tensor]:
    path = Path(ckpt) / ("ema.safetensors" if ema else "model.safetensors")
    if not path.is_file():
        raise CheckpointError(f"{path}: missing")
    return load_file(path)


def load_train_state(ckpt: Path) -> dict:
    path = Path(ckpt) / "train_state.pt"
    if not path.is_file():
        raise CheckpointError(f"{path}: missing")
    return torch.load(path, map_location="cpu", weights_only=True)
