"""frames = "learned": the condition's frames through a keypoint conv encoder trained with the head, end to end
(the loader's pixels and their augmentation, the encoder, training, init_from a frozen-frames run, the Policy)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from dust_model import build as build_model, preset
from dust_model.encoders import PixelEncoder
from dustdata.samples import decode_jpeg
from pipelines.condition import ConditionLayout, build_condition, frame_pixels
from pipelines.config import ConfigError, load
from pipelines.data import LoaderError, MixtureSpec, shift_frames
from pipelines.policy import Policy
from pipelines.train import Trainer
from test_pipeline_data import build, members, take

SIZE = 32


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return build(tmp_path_factory.mktemp("learned") / "franka", episodes=2, frames=12)


def test_the_loader_serves_each_cameras_resized_frame_and_no_frozen_frame_tokens(data):
    spec = MixtureSpec.from_config([{"path": str(data)}], vision_grid=4, pixels=(SIZE, 5))
    frozen = MixtureSpec.from_config([{"path": str(data)}], vision_grid=4)
    info = spec.info()
    assert info["pixels"] == (SIZE, 5) and info["N_c"] == 2 * 5 + 16 and info["D_c"] == frozen.info()["D_c"]
    assert spec.fingerprint != frozen.fingerprint and info["N_v"] == 16   # the world-model target keeps its grid
    batch = take(spec, 1, batch_size=6)[0]
    assert batch["pixels"].dtype == torch.uint8 and tuple(batch["pixels"].shape) == (6, 2, SIZE, SIZE, 3)
    m, lay, d_v = members(data), spec.layout, spec.layout.vision_dim
    for i, key in enumerate(batch["keys"]):
        for c, cam in enumerate(lay.cameras):
            want = frame_pixels(decode_jpeg(m[key][f"{cam}.jpg"]), SIZE)
            np.testing.assert_array_equal(batch["pixels"][i, c].numpy(), want)
            rows = slice(c * 5, (c + 1) * 5)
            assert batch["cond_mask"][i, rows].all()
            assert not batch["cond"][i, rows, :d_v].any()          # no frozen tokens: the model writes these rows
            assert (batch["cond"][i, rows, lay.vision_dim + lay.text_dim + c] == 1).all()
    # the target is still the frozen tower's tokens of t + k
    np.testing.assert_array_equal(batch["future"].numpy(), take(frozen, 1, batch_size=6)[0]["future"].numpy())


def test_shifts_are_edge_padded_crops_drawn_per_frame_and_the_stream_stays_a_function_of_the_batch_index(data):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (3, SIZE, SIZE, 3), dtype=np.uint8)
    out = shift_frames(img, 3, np.random.default_rng(1))
    assert out.shape == img.shape and out.dtype == np.uint8
    for a, b in zip(img, out):   # each output is the input moved by one (dy, dx) with |dy|, |dx| <= 3
        padded = np.pad(a, ((3, 3), (3, 3), (0, 0)), mode="edge")
        assert any(np.array_equal(padded[y:y + SIZE, x:x + SIZE], b) for y in range(7) for x in range(7))
    assert not all(np.array_equal(a, b) for a, b in zip(img, out))
    np.testing.assert_array_equal(out, shift_frames(img, 3, np.random.default_rng(1)))
    spec = MixtureSpec.from_config([{"path": str(data)}], pixels=(SIZE, 5), shift=2)
    a, b = take(spec, 3, batch_size=4), take(spec, 3, batch_size=4)
    assert all(torch.equal(x["pixels"], y["pixels"]) for x, y in zip(a, b))
    later = take(spec, 1, batch_size=4, start_batch=2)[0]   # resuming at batch 2 gives batch 2's shifts
    assert later["keys"] == a[2]["keys"] and torch.equal(later["pixels"], a[2]["pixels"])
    plain = take(MixtureSpec.from_config([{"path": str(data)}], pixels=(SIZE, 5)), 1, batch_size=4)[0]
    assert plain["keys"] == a[0]["keys"] and not torch.equal(plain["pixels"], a[0]["pixels"])
    with pytest.raises(LoaderError, match="only with a learned frame encoder"):
        MixtureSpec.from_config([{"path": str(data)}], shift=2)
    with pytest.raises(LoaderError, match="condition must be embedded or live"):
        MixtureSpec.from_config([{"path": str(data)}], condition="privileged", pixels=(SIZE, 5))


def test_the_encoder_gives_keypoints_where_the_frame_is_and_skips_absent_frames():
    cfg = preset("tiny", cond_dim=12, frame_cameras=2, frame_size=SIZE, keypoints=3)
    torch.manual_seed(0)
    enc = PixelEncoder(cfg)
    with torch.no_grad():   # one keypoint that follows the red channel: its x, y are where the red square is
        for layer in enc.conv:
            if isinstance(layer, torch.nn.Conv2d):
                layer.weight.zero_(), layer.bias.zero_()
        enc.conv[0].weight[:, 0, 2, 2] = 1.0
        for i in (3, 6, 9):
            enc.conv[i].weight[:, :, 1, 1] = torch.eye(enc.conv[i].weight.shape[0], enc.conv[i].weight.shape[1])
        enc.logits.weight.zero_()
        enc.logits.weight[0, :, 0, 0] = 20.0
    pixels = torch.zeros(1, 2, SIZE, SIZE, 3, dtype=torch.uint8)
    pixels[0, 0, 20:28, 4:12, 0] = 255   # lower left
    feat = enc.conv(pixels[:, 0].permute(0, 3, 1, 2).float() / 127.5 - 1).flatten(2)
    att = (enc.logits.weight[:, :, 0, 0] @ feat).softmax(-1)
    x, y = (att @ enc.coords)[0, 0]
    assert x < -0.2 and y > 0.2
    tokens = enc(pixels)
    assert tokens.shape == (1, 2 * 3, 12)
    gone = enc(pixels, present=torch.tensor([[True, False]]))
    torch.testing.assert_close(gone[:, :3], tokens[:, :3])
    assert not gone[:, 3:].any()
    with pytest.raises(ValueError, match=r"the frame encoder takes \[B, 2, 32, 32, 3\]"):
        enc(torch.zeros(1, 3, SIZE, SIZE, 3, dtype=torch.uint8))


def test_film_starts_as_the_unconditioned_encoder_and_then_reads_the_instruction():
    cfg = preset("tiny", cond_dim=12, frame_cameras=2, frame_size=SIZE, keypoints=3, frame_film=True)
    torch.manual_seed(0)
    enc = PixelEncoder(cfg)
    assert enc.text == (cfg.vision_dim, 12 - 3) and len(enc.film) == 3
    plain = PixelEncoder(preset("tiny", cond_dim=12, frame_cameras=2, frame_size=SIZE, keypoints=3))
    plain.load_state_dict({k: v for k, v in enc.state_dict().items() if not k.startswith("film.")})
    pixels = torch.randint(0, 255, (2, 2, SIZE, SIZE, 3), dtype=torch.uint8)
    words = torch.randn(2, 1)
    torch.testing.assert_close(enc(pixels, instruction=words), plain(pixels))   # zero-initialized FiLM
    with torch.no_grad():
        for lin in enc.film:
            lin.weight.normal_()
    a, b = enc(pixels, instruction=words), enc(pixels, instruction=-words)
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="needs the instruction"):
        enc(pixels)


def model_batch(cfg, b: int) -> dict:
    """A batch for a model with a learned frame encoder on cameras a, b, ...: frame rows laid out by build_condition."""
    n = cfg.frame_cameras
    lay = ConditionLayout(tuple("abcd"[:n]), vision_dim=cfg.vision_dim, text_dim=cfg.cond_dim - cfg.vision_dim - n - 1,
                          grid=4, max_text_tokens=2, pixels=(SIZE, cfg.keypoints))
    assert lay.tokens == n * cfg.keypoints + 2 and lay.dim == cfg.cond_dim
    cond, mask = build_condition(dict.fromkeys(lay.cameras), np.ones((2, lay.text_dim), np.float32), np.ones(2, bool), lay)
    return {"cond": torch.tensor(cond)[None].expand(b, -1, -1).contiguous(),
            "cond_mask": torch.tensor(mask)[None].expand(b, -1),
            "state": torch.randn(b, cfg.state_dim), "state_mask": torch.ones(b, cfg.state_dim, dtype=torch.bool),
            "action": torch.randn(b, cfg.chunk, cfg.action_dim),
            "action_mask": torch.ones(b, cfg.chunk, cfg.action_dim, dtype=torch.bool),
            "future": torch.randn(b, cfg.vision_tokens, cfg.vision_dim), "future_mask": torch.ones(b, dtype=torch.bool),
            "embodiment": torch.zeros(b, dtype=torch.long),
            "pixels": torch.randint(0, 255, (b, n, SIZE, SIZE, 3), dtype=torch.uint8)}


def test_every_model_trains_its_encoder_from_the_action_loss():
    cfg = preset("tiny", frame_cameras=2, frame_size=SIZE, keypoints=3)
    batch = model_batch(cfg, 3)
    for name, film in (("dust", False), ("dust", True), ("groot_dit", False), ("flare", True)):
        torch.manual_seed(0)
        model = build_model(name, replace(cfg, frame_film=film))
        conv0 = model.enc.frames.conv[0].weight.detach().clone()
        film0 = None if not film else model.enc.frames.film[0].weight.detach().clone()
        opt = torch.optim.Adam(model.parameters(), 1e-2)
        for step in range(3):   # AdaLN-Zero gates start closed: the condition's gradient flows from step 2 on
            out = model.loss(batch, torch.Generator().manual_seed(step))
            opt.zero_grad()
            out[0].backward()
            opt.step()
        assert not torch.equal(model.enc.frames.conv[0].weight, conv0), name
        if film:   # the instruction reaches the encoder through its FiLM layers
            assert not torch.equal(model.enc.frames.film[0].weight, film0), name
        with pytest.raises(ValueError, match="needs `pixels`"):
            model.loss({k: v for k, v in batch.items() if k != "pixels"}, torch.Generator().manual_seed(0))


def test_the_auxiliary_head_regresses_the_chunk_from_the_keypoints_in_training_only():
    cfg = preset("tiny", frame_cameras=1, frame_size=SIZE, keypoints=2, frame_aux=0.5)
    batch = model_batch(cfg, 4)
    torch.manual_seed(0)
    model = build_model("dust", cfg)
    total, parts = model.loss(batch, torch.Generator().manual_seed(0))
    assert set(parts) == {"action", "wm", "frame_bc"}
    torch.testing.assert_close(total, parts["action"] + parts["wm"] + 0.5 * parts["frame_bc"])
    total.backward()
    assert model.enc.frames.conv[0].weight.grad.abs().sum() > 0   # at once, unlike through the gated blocks
    model.eval()
    with torch.no_grad():
        _, parts = model.loss(batch, torch.Generator().manual_seed(0))
        assert "frame_bc" not in parts
        model.sample(batch, steps=2, generator=torch.Generator().manual_seed(0))
    assert model.enc._aux is None


def acts_as_its_loader_saw(policy, data) -> dict:
    """The Policy's pixels and condition rows for a recorded sample equal the loader's (no shifts), and it acts;
    -> that sample's images."""
    key, m = next(iter(members(data).items()))
    images = {cam: decode_jpeg(m[f"{cam}.jpg"]) for cam in policy.cameras}
    row = policy.prepare(images, np.zeros(8, np.float32), m["instruction.txt"].decode())
    spec = MixtureSpec.from_config([{"path": str(data)}], pixels=policy.layout.pixels)   # the loader without shifts
    batch = next(b for b in take(spec, 12, batch_size=4) if key in b["keys"])
    i = batch["keys"].index(key)
    np.testing.assert_array_equal(row["pixels"], batch["pixels"][i].numpy())
    np.testing.assert_array_equal(row["cond"], batch["cond"][i].numpy())
    np.testing.assert_array_equal(row["cond_mask"], batch["cond_mask"][i].numpy())
    chunk = policy.act(images, np.zeros(8, np.float32), "pick up the cube")
    assert chunk.shape == (policy.chunk, 8) and np.isfinite(chunk).all()
    return images


def test_a_learned_frames_run_trains_resumes_and_acts_as_its_loader_saw(data, tmp_path):
    base = {"preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0, "data": [{"path": str(data)}],
            "frames": "learned", "frame_size": SIZE, "keypoints": 4, "frame_shift": 2, "frame_film": True}
    Trainer(load(base={**base, "out": str(tmp_path / "run")})).fit()
    policy = Policy.load(tmp_path / "run")
    assert policy.layout.pixels == (SIZE, 4) and policy.cfg.frame_cameras == 2 and policy.cfg.frame_film
    images = acts_as_its_loader_saw(policy, data)
    one = policy.act({policy.cameras[0]: images[policy.cameras[0]]}, np.zeros(8, np.float32), "x")   # a camera missing
    assert np.isfinite(one).all()
    # a frozen-frames run as init_from: its head loads, the frame encoder starts fresh
    frozen = {k: v for k, v in base.items() if k not in ("frames", "frame_size", "keypoints", "frame_shift", "frame_film")}
    Trainer(load(base={**frozen, "out": str(tmp_path / "frozen")})).fit()
    t = Trainer(load(base={**base, "out": str(tmp_path / "ft"), "init_from": str(tmp_path / "frozen")}))
    head = Policy.load(tmp_path / "frozen").model.state_dict()
    got = t.model.state_dict()
    assert all(torch.equal(got[k], v) for k, v in head.items())
    with pytest.raises(ConfigError, match="frames must be 'frozen', 'learned' or 'patches'"):
        load(base={**base, "out": "x", "frames": "trained"})
