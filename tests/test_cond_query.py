"""cond_query: the instruction as the query of a cross-attention over the condition's frame tokens
(encoders.CondQuery): the module and every model's gradient (a run, the Policy and init_from: tests/test_cond_film.py;
the trainer's refusal without text: tests/test_privileged.py)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dust_model import preset
from dust_model.encoders import CondQuery
from test_cond_film import condition, each_model_trained, layout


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
    # gates and the output map start closed: the query's gradient flows a step later
    for name, (q0, model) in each_model_trained(tiny(), 4, lambda m: m.enc.cond_query.query.weight).items():
        assert model.enc.cond_query.attn.out_proj.weight.any(), name
        assert not torch.equal(model.enc.cond_query.query.weight, q0), name
