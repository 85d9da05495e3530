"""Instruction dropout and classifier-free guidance on the instruction: the channel that marks the instruction's
tokens, the guided sampler's arithmetic, the trainer masking exactly those tokens, and the Policy and evaluator
accepting guidance only for a run that learned to act without the instruction."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dust_model import build as build_model, preset
from dust_model.sampling import Guided
from dustdata.samples import decode_jpeg
from pipelines.condition import ConditionLayout, instruction_channel
from pipelines.config import ConfigError, load
from pipelines.evaluate import EvalError, evaluate
from pipelines.policy import Policy, PolicyError
from pipelines.train import Trainer
from test_cond_film import condition, layout
from test_pipeline_data import build, members


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return build(tmp_path_factory.mktemp("guidance") / "franka", episodes=2, frames=12)


def batch_of(cfg, lay: ConditionLayout, b: int = 3) -> dict:
    cond, mask = condition(lay, np.random.default_rng(2).normal(size=(2, lay.text_dim)).astype(np.float32), b)
    return {"cond": cond, "cond_mask": mask, "cond_text": cond[..., instruction_channel(lay)] > 0.5,
            "state": torch.randn(b, cfg.state_dim), "state_mask": torch.ones(b, cfg.state_dim, dtype=torch.bool),
            "action": torch.zeros(b, cfg.chunk, cfg.action_dim),
            "action_mask": torch.zeros(b, cfg.chunk, cfg.action_dim, dtype=torch.bool),
            "future": torch.zeros(b, cfg.vision_tokens, cfg.vision_dim), "future_mask": torch.zeros(b, dtype=torch.bool),
            "embodiment": torch.zeros(b, dtype=torch.long)}


def test_the_instruction_channel_of_each_condition():
    lay = ConditionLayout(("side", "wrist"), vision_dim=8, text_dim=10, grid=4, max_text_tokens=2)
    assert instruction_channel(lay) == lay.dim - 1   # the text source's one-hot
    scene = ConditionLayout((), 8, 10, scene=(6, 5))
    assert instruction_channel(scene, ["kind", "instruction", "x", "y", "valid"]) == 1
    assert instruction_channel(scene, ["kind", "role:target", "x", "y", "valid"]) is None
    assert instruction_channel(ConditionLayout(("side",), 8, 10, vlm=(20, 32))) is None


def test_guidance_is_the_free_velocity_plus_w_times_what_the_instruction_adds():
    cfg = preset("tiny", vision_dim=8, cond_dim=8 + 10 + 3)
    lay = layout(cfg)
    for name in ("dust", "groot_dit"):
        torch.manual_seed(0)
        model = build_model(name, cfg).eval()
        for p in model.parameters():   # AdaLN-Zero starts with every gate closed: open them so the condition matters
            p.data.add_(0.05 * torch.randn_like(p))
        batch = batch_of(cfg, lay)
        args = (torch.randn(3, cfg.chunk, cfg.action_dim), torch.full((3,), 0.3))
        if name == "dust":
            args += (torch.randn(3, cfg.vision_tokens, cfg.vision_dim), torch.full((3,), 0.5))
        with torch.no_grad():
            cond = model.velocity(batch, *args)[0]
            free = model.velocity({**batch, "cond_mask": batch["cond_mask"] & ~batch["cond_text"]}, *args)[0]
            assert not torch.allclose(cond, free)   # the instruction's tokens change the velocity
            for w in (0.0, 1.0, 2.5):
                torch.testing.assert_close(Guided(model, w, batch).velocity(batch, *args)[0], free + w * (cond - free))
            # the sampler: w = 1 is the plain sampler, to the bit; w != 1 costs two evaluations per step
            plain = model.sample(batch, steps=3, generator=torch.Generator().manual_seed(1))
            one = model.sample(batch, steps=3, generator=torch.Generator().manual_seed(1), guidance=1.0)
            two = model.sample(batch, steps=3, generator=torch.Generator().manual_seed(1), guidance=2.0)
        assert torch.equal(plain["action"], one["action"]) and two["nfe"] == 2 * plain["nfe"]
        assert not torch.allclose(two["action"], plain["action"])
    # a row with nothing but the instruction keeps its tokens (no guidance there) rather than attending to nothing
    batch = batch_of(cfg, lay, 2)
    batch["cond_mask"] = batch["cond_mask"].clone()   # an expanded view: its rows share memory
    batch["cond_mask"][1] = batch["cond_text"][1]
    g = Guided(model, 2.0, batch)
    assert torch.equal(g.free_mask[1], batch["cond_mask"][1])
    assert torch.equal(g.free_mask[0], batch["cond_mask"][0] & ~batch["cond_text"][0])
    with pytest.raises(ValueError, match="cond_text"):
        Guided(model, 2.0, {k: v for k, v in batch.items() if k != "cond_text"})


def test_dropout_masks_exactly_the_instructions_tokens_of_the_dropped_samples(data, tmp_path):
    base = {"preset": "tiny", "steps": 2, "batch_size": 8, "num_workers": 0, "data": [{"path": str(data)}]}
    t = Trainer(load(base={**base, "out": str(tmp_path / "drop"), "instruction_dropout": 0.5}))
    batch, _ = t._batch(iter(t.loader))
    raw = next(iter(Trainer(load(base={**base, "out": str(tmp_path / "raw")})).loader))   # the same stream
    text = raw["cond"][..., t.instruction_channel] > 0.5
    assert text.any(1).all()
    dropped = (raw["cond_mask"] & text).any(1) & ~(batch["cond_mask"] & text).any(1)
    assert 0 < int(dropped.sum()) < len(dropped)   # some samples lost their instruction, not all
    torch.testing.assert_close(batch["cond_mask"] | (text & dropped[:, None]), raw["cond_mask"])
    assert torch.equal(batch["cond_mask"] & ~text, raw["cond_mask"] & ~text)   # the frames are never dropped
    with pytest.raises(ConfigError, match="instruction_dropout is a fraction"):
        load(base={**base, "out": str(tmp_path / "bad"), "instruction_dropout": 1.0})


def test_state_dropout_masks_the_whole_state_of_the_dropped_samples_only(data, tmp_path):
    base = {"preset": "tiny", "steps": 2, "batch_size": 8, "num_workers": 0, "data": [{"path": str(data)}]}
    t = Trainer(load(base={**base, "out": str(tmp_path / "drop"), "state_dropout": 0.5}))
    batch, _ = t._batch(iter(t.loader))
    raw = next(iter(Trainer(load(base={**base, "out": str(tmp_path / "raw")})).loader))   # the same stream
    assert raw["state_mask"].any(1).all()
    dropped = ~batch["state_mask"].any(1)
    assert 0 < int(dropped.sum()) < len(dropped)   # some samples lost their state, not all
    torch.testing.assert_close(batch["state_mask"], raw["state_mask"] & ~dropped[:, None])
    assert torch.equal(batch["state"], raw["state"]) and torch.equal(batch["cond_mask"], raw["cond_mask"])
    total, parts = t.loss_module(batch, t.generator)   # the state encoder reads state * mask: zeros
    assert torch.isfinite(total)
    with pytest.raises(ConfigError, match="state_dropout is a fraction"):
        load(base={**base, "out": str(tmp_path / "bad"), "state_dropout": 1.0})


def test_only_a_run_trained_with_dropout_acts_and_evaluates_with_guidance(data, tmp_path):
    base = {"preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0, "data": [{"path": str(data)}]}
    Trainer(load(base={**base, "out": str(tmp_path / "plain")})).fit()
    Trainer(load(base={**base, "out": str(tmp_path / "cfg"), "instruction_dropout": 0.2})).fit()
    key, m = next(iter(members(data).items()))
    plain, guided = Policy.load(tmp_path / "plain"), Policy.load(tmp_path / "cfg")
    images = {cam: decode_jpeg(m[f"{cam}.jpg"]) for cam in guided.cameras}
    assert guided.instruction_channel == guided.layout.dim - 1 and guided.guidable and not plain.guidable
    chunk = guided.act(images, np.zeros(8, np.float32), "pick up the cube", guidance=3.0)
    assert chunk.shape == (guided.chunk, 8) and np.isfinite(chunk).all() and guided.last_nfe == 8
    with pytest.raises(PolicyError, match="trained with instruction_dropout = 0"):
        plain.act(images, np.zeros(8, np.float32), "pick up the cube", guidance=3.0)
    with pytest.raises(EvalError, match="guidance 2: this run was trained with instruction_dropout = 0"):
        evaluate(tmp_path / "plain", tasks=["press_button"], episodes=1, guidance=2.0, out=tmp_path / "e")
    with pytest.raises(EvalError, match="guidance 2: the policy has no instruction tokens"):
        evaluate("expert", tasks=["press_button"], episodes=1, guidance=2.0, out=tmp_path / "e")
    with pytest.raises(EvalError, match="guidance W must be a finite number"):
        evaluate(tmp_path / "cfg", tasks=["press_button"], episodes=1, guidance=-1.0, out=tmp_path / "e")
