"""cond_query: the instruction as the query of a cross-attention over the condition's frame tokens
(encoders.CondQuery), end to end (the module, every model's gradient, the trainer's refusal without text,
init_from a run without it, the Policy)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dust_model import build as build_model, preset
from dust_model.encoders import CondQuery
from dustdata.samples import decode_jpeg
from pipelines.config import load
from pipelines.policy import Policy
from pipelines.train import Trainer
from test_cond_film import condition, layout
from test_pipeline_data import build, members


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return build(tmp_path_factory.mktemp("query") / "franka", episodes=2, frames=12)


def tiny(**kw):
    return preset("tiny", vision_dim=8, cond_dim=8 + 10 + 3, cond_query_sources=3, **kw)


def test_the_readout_starts_at_zero_then_reads_the_frames_where_the_instruction_points():
    cfg = tiny()
    lay = layout(cfg)
    query = CondQuery(cfg)
    assert query.text == (8, 8 + 10)
    words = np.random.default_rng(1).normal(size=(2, 10)).astype(np.float32)
    raw, mask = condition(lay, words, 2)
    out = torch.randn(2, lay.tokens, cfg.cond_out)
    torch.testing.assert_close(query(raw, mask, out), out)   # zero-initialized output map
    with torch.no_grad():
        query.attn.out_proj.weight.normal_()
    a = query(raw, mask, out)
    frames = 2 * lay.vision_tokens
    text = slice(frames, frames + 2)
    torch.testing.assert_close(a[:, :frames], out[:, :frames])   # the frame tokens pass unchanged
    assert not torch.allclose(a[:, text], out[:, text])
    torch.testing.assert_close(a[:, text.stop:], out[:, text.stop:])   # padding stays as it was
    read = a[:, text] - out[:, text]
    torch.testing.assert_close(read[:, 0], read[:, 1])   # one readout, added to every text token
    # another instruction, another query; other frame tokens, another readout; the text tokens are no keys
    other, _ = condition(lay, -words, 2)
    assert not torch.allclose(query(other, mask, out)[:, text], a[:, text])
    moved = out.clone()
    moved[:, :frames] += 1.0
    assert not torch.allclose(query(raw, mask, moved)[:, text] - moved[:, text], read)
    told = out.clone()
    told[:, text] += 1.0
    torch.testing.assert_close(query(raw, mask, told)[:, text] - told[:, text], read)
    # a sample without any frame reads nothing (no NaN from an empty softmax)
    blind = mask.clone()
    blind[:, :frames] = False
    got = query(raw * blind[..., None], blind, out)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, out)
    with pytest.raises(ValueError, match="cond_query needs a frame source and text channels"):
        CondQuery(preset("tiny", vision_dim=8, cond_dim=8 + 3, cond_query_sources=3))


def test_every_model_learns_its_query_from_the_loss():
    cfg = tiny()
    lay = layout(cfg)
    cond, mask = condition(lay, np.random.default_rng(2).normal(size=(2, 10)).astype(np.float32), 3)
    batch = {"cond": cond, "cond_mask": mask, "state": torch.randn(3, cfg.state_dim),
             "state_mask": torch.ones(3, cfg.state_dim, dtype=torch.bool),
             "action": torch.randn(3, cfg.chunk, cfg.action_dim),
             "action_mask": torch.ones(3, cfg.chunk, cfg.action_dim, dtype=torch.bool),
             "future": torch.randn(3, cfg.vision_tokens, cfg.vision_dim), "future_mask": torch.ones(3, dtype=torch.bool),
             "embodiment": torch.zeros(3, dtype=torch.long)}
    for name in ("dust", "groot_dit", "flare"):
        torch.manual_seed(0)
        model = build_model(name, cfg)
        q0 = model.enc.cond_query.query.weight.detach().clone()
        opt = torch.optim.Adam(model.parameters(), 1e-2)
        for step in range(4):   # gates and the output map start closed: the query's gradient flows a step later
            loss = model.loss(batch, torch.Generator().manual_seed(step))[0]
            opt.zero_grad()
            loss.backward()
            opt.step()
        assert model.enc.cond_query.attn.out_proj.weight.any(), name
        assert not torch.equal(model.enc.cond_query.query.weight, q0), name


def test_a_query_run_trains_acts_and_starts_its_query_fresh_from_a_run_without_one(data, tmp_path):
    base = {"preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0, "data": [{"path": str(data)}]}
    Trainer(load(base={**base, "out": str(tmp_path / "plain")})).fit()
    Trainer(load(base={**base, "out": str(tmp_path / "query"), "cond_query": True})).fit()
    policy = Policy.load(tmp_path / "query")
    assert policy.cfg.cond_query_sources == len(policy.cameras) + 1
    key, m = next(iter(members(data).items()))
    images = {cam: decode_jpeg(m[f"{cam}.jpg"]) for cam in policy.cameras}
    chunk = policy.act(images, np.zeros(8, np.float32), "pick up the cube")
    assert chunk.shape == (policy.chunk, 8) and np.isfinite(chunk).all()
    # init_from a run without it: every weight it has loads, the readout starts at zero
    t = Trainer(load(base={**base, "out": str(tmp_path / "ft"), "cond_query": True,
                           "init_from": str(tmp_path / "plain")}))
    head, got = Policy.load(tmp_path / "plain").model.state_dict(), t.model.state_dict()
    assert all(torch.equal(got[k], v) for k, v in head.items())
    assert not got["enc.cond_query.attn.out_proj.weight"].any()
    with pytest.raises(Exception, match="cond_query_sources"):
        Trainer(load(base={**base, "out": str(tmp_path / "back"), "init_from": str(tmp_path / "query")}))

