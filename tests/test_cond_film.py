"""cond_film: the condition's frame tokens FiLM'd by the instruction (encoders.CondFiLM), end to end (the
module, every model's gradient, the trainer's refusal without text, init_from a run without it, the Policy; the
run, Policy and init_from test also for cond_query)"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dust_model import build as build_model, preset
from dust_model.encoders import CondFiLM
from dustdata.samples import decode_jpeg
from pipelines.condition import ConditionLayout, build_condition
from pipelines.config import load
from pipelines.policy import Policy
from pipelines.train import Trainer
from test_pipeline_data import build, members


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return build(tmp_path_factory.mktemp("film") / "franka", episodes=2, frames=12)


def layout(cfg) -> ConditionLayout:
    """Two cameras, two text tokens, laid out as the loader does for cfg's vision_dim and cond_dim."""
    lay = ConditionLayout(("a", "b"), vision_dim=cfg.vision_dim, text_dim=cfg.cond_dim - cfg.vision_dim - 3, grid=4,
                          max_text_tokens=2)
    assert lay.dim == cfg.cond_dim
    return lay


def condition(lay: ConditionLayout, text: np.ndarray, b: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    frames = {cam: rng.normal(size=(lay.vision_tokens, lay.vision_dim)).astype(np.float32) for cam in lay.cameras}
    cond, mask = build_condition(frames, text, np.ones(len(text), bool), lay)
    return torch.tensor(cond)[None].expand(b, -1, -1).contiguous(), torch.tensor(mask)[None].expand(b, -1)


def acts_on_a_sample(policy, data) -> None:
    """The policy acts on a sample's frames of `data`: a finite chunk of its shape."""
    _, m = next(iter(members(data).items()))
    images = {cam: decode_jpeg(m[f"{cam}.jpg"]) for cam in policy.cameras}
    chunk = policy.act(images, np.zeros(8, np.float32), "pick up the cube")
    assert chunk.shape == (policy.chunk, 8) and np.isfinite(chunk).all()


def loss_batch(cfg, cond: torch.Tensor, mask: torch.Tensor) -> dict:
    """A model batch around a condition: random state, chunk and future of cfg's sizes."""
    b = len(cond)
    return {"cond": cond, "cond_mask": mask, "state": torch.randn(b, cfg.state_dim),
            "state_mask": torch.ones(b, cfg.state_dim, dtype=torch.bool),
            "action": torch.randn(b, cfg.chunk, cfg.action_dim),
            "action_mask": torch.ones(b, cfg.chunk, cfg.action_dim, dtype=torch.bool),
            "future": torch.randn(b, cfg.vision_tokens, cfg.vision_dim), "future_mask": torch.ones(b, dtype=torch.bool),
            "embodiment": torch.zeros(b, dtype=torch.long)}


def test_film_starts_as_the_identity_then_moves_frame_tokens_only_by_the_instruction():
    cfg = preset("tiny", vision_dim=8, cond_dim=8 + 10 + 3, cond_film_sources=3)
    lay = layout(cfg)
    film = CondFiLM(cfg)
    assert film.text == (8, 8 + 10)
    words = np.random.default_rng(1).normal(size=(2, 10)).astype(np.float32)
    raw, mask = condition(lay, words, 2)
    out = torch.randn(2, lay.tokens, cfg.cond_out)
    torch.testing.assert_close(film(raw, mask, out), out)   # zero-initialized
    with torch.no_grad():
        film.map.weight.normal_()
    a = film(raw, mask, out)
    frames = slice(0, 2 * lay.vision_tokens)
    assert not torch.allclose(a[:, frames], out[:, frames])
    torch.testing.assert_close(a[:, frames.stop:], out[:, frames.stop:])   # the text tokens pass unchanged
    # the mean of the real text tokens' channels is what it reads: another instruction, another FiLM
    other, _ = condition(lay, -words, 2)
    assert not torch.allclose(film(other, mask, out)[:, frames], a[:, frames])
    # a camera the sample lacks stays padding
    gone = mask.clone()
    gone[:, lay.vision_tokens:2 * lay.vision_tokens] = False
    raw_gone = raw * gone[..., None]
    b = film(raw_gone, gone, out * gone[..., None])
    assert not b[:, lay.vision_tokens:2 * lay.vision_tokens].any()
    with pytest.raises(ValueError, match="cond_film needs a frame source and text channels"):
        CondFiLM(preset("tiny", vision_dim=8, cond_dim=8 + 3, cond_film_sources=3))


def each_model_trained(cfg, steps: int, weight) -> dict:
    """dust, groot_dit and flare on one random batch of cfg's condition, `steps` Adam steps each ->
    {name: (weight(model) before, the model after)}."""
    lay = layout(cfg)
    cond, mask = condition(lay, np.random.default_rng(2).normal(size=(2, 10)).astype(np.float32), 3)
    batch = loss_batch(cfg, cond, mask)
    got = {}
    for name in ("dust", "groot_dit", "flare"):
        torch.manual_seed(0)
        model = build_model(name, cfg)
        before = weight(model).detach().clone()
        opt = torch.optim.Adam(model.parameters(), 1e-2)
        for step in range(steps):
            loss = model.loss(batch, torch.Generator().manual_seed(step))[0]
            opt.zero_grad()
            loss.backward()
            opt.step()
        got[name] = (before, model)
    return got


def test_every_model_learns_its_film_from_the_loss():
    cfg = preset("tiny", vision_dim=8, cond_dim=8 + 10 + 3, cond_film_sources=3)
    # AdaLN-Zero gates start closed: the condition's gradient flows from step 2 on
    for name, (w0, model) in each_model_trained(cfg, 3, lambda m: m.enc.cond_film.map.weight).items():
        assert not torch.equal(model.enc.cond_film.map.weight, w0), name


@pytest.mark.parametrize("key, zero", [("cond_film", "enc.cond_film.map.weight"),
                                       ("cond_query", "enc.cond_query.attn.out_proj.weight")])
def test_a_run_trains_acts_and_starts_its_instruction_module_fresh_from_a_run_without_one(data, tmp_path, key, zero):
    """cond_film and cond_query (tests/test_cond_query.py) alike: the Policy acts; init_from a run without it loads
    every weight that run has and starts the module at the identity; the other way round is refused."""
    base = {"preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0, "data": [{"path": str(data)}]}
    Trainer(load(base={**base, "out": str(tmp_path / "plain")})).fit()
    Trainer(load(base={**base, "out": str(tmp_path / "with"), key: True})).fit()
    policy = Policy.load(tmp_path / "with")
    assert getattr(policy.cfg, f"{key}_sources") == len(policy.cameras) + 1
    acts_on_a_sample(policy, data)
    t = Trainer(load(base={**base, "out": str(tmp_path / "ft"), key: True, "init_from": str(tmp_path / "plain")}))
    head, got = Policy.load(tmp_path / "plain").model.state_dict(), t.model.state_dict()
    assert all(torch.equal(got[k], v) for k, v in head.items())
    assert not got[zero].any()
    with pytest.raises(Exception, match=f"{key}_sources"):
        Trainer(load(base={**base, "out": str(tmp_path / "back"), "init_from": str(tmp_path / "with")}))


def test_with_a_learned_frame_encoder_the_text_rows_are_the_loaders_whatever_the_encoder_writes():
    from test_learned_frames import model_batch

    for encoder in ("keypoints", "patches"):
        cfg = preset("tiny", frame_cameras=2, frame_size=32, keypoints=4, frame_encoder=encoder, cond_film_sources=3)
        torch.manual_seed(0)
        enc = build_model("dust", cfg).enc
        batch = model_batch(cfg, 3)
        with torch.no_grad():
            enc.frames.out.bias[-1] = 2.0   # the encoder's rows now carry the text source's channel
            enc.cond_film.map.weight.normal_()
            enc.cond_film.map.bias.normal_()
        rows, mask = 2 * 4, batch["cond_mask"]
        written = torch.cat([batch["cond"][:, :rows] + enc.frames(batch["pixels"], mask[:, :rows:4]),
                             batch["cond"][:, rows:]], 1)
        want = enc.cond_film(batch["cond"], mask, enc.cond(written, mask))
        torch.testing.assert_close(enc.condition(batch), want)
        assert not torch.allclose(want, enc.cond_film(written, mask, enc.cond(written, mask)))   # the check can fail
