"""`dustdata tower fit`: a SigLIP tower fitted offline by masked image modelling, loaded by siglip:DIR."""
from __future__ import annotations

import json

import numpy as np
import pytest
from safetensors.numpy import load_file

from dustdata.cli import main
from dustdata.embed import EmbedError, load_vision
from dustdata.embed.tower import FitConfig, fit
from dustdata.shards.manifest import load_manifest
from pipelines.config import load
from pipelines.policy import Policy, PolicyError
from pipelines.train import Trainer

SMALL = FitConfig(hidden=32, layers=1, heads=2, decoder_hidden=32, decoder_layers=1, steps=40, batch_size=8,
                  lr=3e-3, ckpt_every=3, max_frames=200)


def weights(folder) -> dict:
    return load_file(folder / "model.safetensors")


def test_the_fitted_tower_loads_as_a_siglip_checkpoint_and_embeds(make_dataset, tmp_path, capsys):
    ds = make_dataset(size=(32, 32), episodes=2, frames=10)
    out = tmp_path / "tower"
    argv = ["tower", "fit", str(ds), "-o", str(out), *[a for f, v in (("hidden", 32), ("layers", 1), ("heads", 2),
            ("decoder-hidden", 32), ("decoder-layers", 1), ("steps", 40), ("batch-size", 8), ("lr", 3e-3))
            for a in (f"--{f}", str(v))]]
    assert main(argv) == 0
    assert "embed with: dustdata embed DATASET --embedder siglip:" in capsys.readouterr().out
    assert {p.name for p in out.iterdir()} == {"config.json", "model.safetensors", "preprocessor_config.json",
                                               "fit.json"}
    summary = json.loads((out / "fit.json").read_text())
    assert summary["frames"] == 2 * 10 * 2 and summary["steps"] == 40
    assert summary["loss_last"] < summary["loss_first"]   # it learns to fill in the masked patches
    tower = load_vision(f"siglip:{out}")
    assert tower.grid == (16, 16) and tower.dim == 32 and tower.input_size == 32
    frames = np.random.default_rng(0).integers(0, 255, (3, 32, 32, 3), np.uint8)
    assert tower.pooled(frames).shape == (3, 64, 32)
    assert main(["stats", str(ds)]) == 0
    assert main(["embed", str(ds), "-o", str(tmp_path / "emb"), "--embedder", f"siglip:{out}"]) == 0
    e = load_manifest(tmp_path / "emb")["embedder"]
    assert e["backend"] == "siglip" and e["weights_sha256"] == tower.weights_sha256 and e["dim"] == 32
    # a run on these embeddings finds its tower where the datasets were embedded from, hash checked
    Trainer(load(base={"out": str(tmp_path / "run"), "preset": "tiny", "steps": 1, "batch_size": 4, "num_workers": 0,
                       "data": [{"path": str(tmp_path / "emb")}]})).fit()
    assert Policy.load(tmp_path / "run").tower.weights_sha256 == tower.weights_sha256
    assert main(argv) == 0   # a finished fit is left as it is
    with pytest.raises(EmbedError, match="fitted with other settings"):
        fit(ds, out, cfg=FitConfig(hidden=32, layers=1, heads=2, steps=2))
    out.rename(tmp_path / "moved")
    with pytest.raises(PolicyError, match="pass vision='siglip:DIR'"):
        Policy.load(tmp_path / "run")
    assert Policy.load(tmp_path / "run", vision=f"siglip:{tmp_path / 'moved'}").tower.dim == 32


def test_a_killed_fit_resumes_to_the_same_weights(make_dataset, tmp_path, monkeypatch):
    import torch

    ds = make_dataset(size=(32, 32), episodes=2, frames=6)
    cfg = FitConfig(**{**SMALL.__dict__, "steps": 8})
    fit(ds, tmp_path / "unbroken", cfg=cfg)

    real = torch.optim.AdamW.step
    calls = {"n": 0}

    def dies_at_step_5(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real(self, *a, **kw)

    monkeypatch.setattr(torch.optim.AdamW, "step", dies_at_step_5)
    with pytest.raises(KeyboardInterrupt):
        fit(ds, tmp_path / "broken", cfg=cfg)
    monkeypatch.setattr(torch.optim.AdamW, "step", real)
    assert (tmp_path / "broken" / ".fit" / "state.pt").is_file() and not (tmp_path / "broken" / "config.json").exists()
    fit(ds, tmp_path / "broken", cfg=cfg)
    a, b = weights(tmp_path / "unbroken"), weights(tmp_path / "broken")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    assert not (tmp_path / "broken" / ".fit").exists()


def test_frames_that_cannot_make_a_16x16_grid_are_refused(make_dataset, tmp_path):
    with pytest.raises(EmbedError, match="square frames"):
        fit(make_dataset("wide", size=(32, 48), episodes=1, frames=4), tmp_path / "a", cfg=SMALL)
    with pytest.raises(EmbedError, match="multiple of 16"):
        fit(make_dataset("odd", size=(40, 40), episodes=1, frames=4), tmp_path / "b", cfg=SMALL)
    with pytest.raises(EmbedError, match="no camera 'top'"):
        fit(make_dataset("c", size=(32, 32), episodes=1, frames=4), tmp_path / "c", cameras=["top"], cfg=SMALL)
