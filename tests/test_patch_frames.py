"""frames = "patches": the condition's frames as ViT's patch embedding of the raw frame (each cell's area-averaged
pixels and its position, a Linear trained with the head), end to end: the encoder, training, the Policy."""
from __future__ import annotations

import pytest
import torch

from dust_model import build as build_model, preset
from dust_model.encoders import PatchEncoder
from pipelines.config import ConfigError, load
from pipelines.policy import Policy
from pipelines.train import Trainer
from test_learned_frames import SIZE, acts_as_its_loader_saw, model_batch
from test_pipeline_data import build


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return build(tmp_path_factory.mktemp("patches") / "franka", episodes=2, frames=12)


def test_each_cell_is_its_pooled_pixels_and_its_position_and_absent_frames_are_zero():
    cfg = preset("tiny", cond_dim=12, frame_cameras=2, frame_size=SIZE, keypoints=16, frame_encoder="patches",
                 patch_pool=2)
    enc = PatchEncoder(cfg)
    assert enc.keypoints == 16 and enc.feature_dim == 3 * 2 * 2 + 64
    pixels = torch.zeros(1, 2, SIZE, SIZE, 3, dtype=torch.uint8)
    pixels[0, 0, 8:12, 20:24, 0] = 255   # red, in cell (row 1, column 2) of the 4 x 4 grid, its upper right quarter
    feats = enc.features(pixels)
    assert feats.shape == (1, 2 * 16, enc.feature_dim)
    rgb = feats[0, :16, :12].reshape(16, 2, 2, 3)                    # [cell, y, x, channel] in [-1, 1]
    cell = 1 * 4 + 2
    assert rgb[cell, 0, 1, 0] == 1.0 and (rgb[cell, :, :, 0].sum() == -2.0)   # the 8 x 8 cell pooled to 2 x 2: one red
    assert (rgb[cell, :, :, 1:] == -1).all()
    others = torch.cat([rgb[:cell], rgb[cell + 1:]])
    assert (others == -1).all()
    torch.testing.assert_close(feats[0, 0, 12:], feats[0, 16, 12:])  # the same cell of both cameras: one position
    assert not torch.equal(feats[0, 0, 12:], feats[0, 1, 12:])
    tokens = enc(pixels)
    gone = enc(pixels, present=torch.tensor([[True, False]]))
    torch.testing.assert_close(gone[:, :16], tokens[:, :16])
    assert tokens.shape == (1, 32, 12) and not gone[:, 16:].any()
    with pytest.raises(ValueError, match=r"the frame encoder takes \[B, 2, 32, 32, 3\]"):
        enc(torch.zeros(1, 2, 16, 16, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="a multiple of g \\* patch_pool"):
        PatchEncoder(preset("tiny", cond_dim=12, frame_cameras=1, frame_size=36, keypoints=16, patch_pool=4))
    with pytest.raises(ValueError, match="square grid"):
        PatchEncoder(preset("tiny", cond_dim=12, frame_cameras=1, frame_size=SIZE, keypoints=12))
    with pytest.raises(ValueError, match="frame_film needs text channels"):
        PatchEncoder(preset("tiny", vision_dim=8, cond_dim=10, frame_cameras=1, frame_size=SIZE, keypoints=16,
                            frame_film=True))


def test_frame_film_starts_as_the_identity_then_moves_each_cell_by_the_instruction():
    cfg = preset("tiny", vision_dim=8, cond_dim=8 + 6 + 3, frame_cameras=2, frame_size=SIZE, keypoints=16,
                 frame_encoder="patches", patch_pool=2, frame_film=True)
    enc = PatchEncoder(cfg)
    assert enc.text == (8, 14) and enc.film.in_features == 6
    pixels = torch.randint(0, 256, (2, 2, SIZE, SIZE, 3), dtype=torch.uint8)
    words = torch.randn(2, 6)
    feats = enc.features(pixels)
    plain = PatchEncoder.__mro__[1].project(enc, feats)
    torch.testing.assert_close(enc(pixels, instruction=words), plain)   # zero-initialized
    with torch.no_grad():
        enc.film.weight.normal_()
    a = enc(pixels, instruction=words)
    assert not torch.allclose(a, plain)
    assert not torch.allclose(enc(pixels, instruction=-words), a)   # another instruction, another FiLM
    gone = enc(pixels, present=torch.tensor([[True, False], [True, True]]), instruction=words)
    assert not gone[0, 16:].any() and torch.allclose(gone[1], a[1])   # an absent frame stays padding
    with pytest.raises(ValueError, match="needs the instruction vector"):
        enc(pixels)
    # the model hands it the instruction vector (the mean of the loader's text tokens) and learns it from the loss
    model = build_model("dust", preset("tiny", frame_cameras=2, frame_size=SIZE, keypoints=4,
                                       frame_encoder="patches", frame_film=True))
    batch = model_batch(model.cfg, 3)
    w0 = model.enc.frames.film.weight.detach().clone()
    opt = torch.optim.Adam(model.parameters(), 1e-2)
    for step in range(4):
        total, _ = model.loss(batch, torch.Generator().manual_seed(step))
        opt.zero_grad()
        total.backward()
        opt.step()
    assert not torch.equal(model.enc.frames.film.weight, w0)


def test_every_model_trains_the_patch_embedding_from_the_action_loss():
    cfg = preset("tiny", frame_cameras=2, frame_size=SIZE, keypoints=4, frame_encoder="patches", frame_aux=0.5)
    batch = model_batch(cfg, 3)
    for name in ("dust", "groot_dit"):
        torch.manual_seed(0)
        model = build_model(name, cfg)
        assert isinstance(model.enc.frames, PatchEncoder)
        w0 = model.enc.frames.out.weight.detach().clone()
        opt = torch.optim.Adam(model.parameters(), 1e-2)
        for step in range(3):
            total, parts = model.loss(batch, torch.Generator().manual_seed(step))
            assert "frame_bc" in parts   # the auxiliary head reads the patch features as it reads keypoints
            opt.zero_grad()
            total.backward()
            opt.step()
        assert not torch.equal(model.enc.frames.out.weight, w0), name


def test_a_patches_run_trains_and_acts_as_its_loader_saw(data, tmp_path):
    base = {"preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0, "data": [{"path": str(data)}],
            "frames": "patches", "frame_size": SIZE, "patch_grid": 2, "patch_pool": 4, "frame_shift": 2}
    Trainer(load(base={**base, "out": str(tmp_path / "run")})).fit()
    policy = Policy.load(tmp_path / "run")
    assert policy.layout.pixels == (SIZE, 4) and policy.cfg.frame_encoder == "patches"
    assert isinstance(policy.model.enc.frames, PatchEncoder) and policy.model.enc.frames.pool == 4
    acts_as_its_loader_saw(policy, data)
    with pytest.raises(ConfigError, match="multiple of patch_grid x patch_pool"):
        load(base={**base, "out": "x", "patch_pool": 3})
