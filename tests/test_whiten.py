"""Whitening of the condition's frozen features (`arch.cond_whiten`): the blocks each layout whitens, the fitted
ZCA transform, and the trainer fitting it once, saving it with the weights (and the EMA's), keeping it on resume,
and the policy acting through it."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dust_model.blocks import CondEncoder
from dustdata.samples import decode_jpeg
from pipelines import checkpoint
from pipelines.condition import ConditionLayout, whitening_blocks
from pipelines.config import load
from pipelines.policy import Policy
from pipelines.train import Trainer
from test_pipeline_data import build, members


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return build(tmp_path_factory.mktemp("whiten") / "franka", episodes=2, frames=12)


def test_the_blocks_of_each_condition():
    lay = ConditionLayout(("side", "wrist"), vision_dim=8, text_dim=10, grid=4, max_text_tokens=2)
    assert whitening_blocks(lay) == [(0, 8), (8, 18)]   # frames, text; the source one-hots stay
    assert whitening_blocks(ConditionLayout(("side",), 8, 10, pixels=(32, 4))) == [(8, 18)]   # learned frame rows
    assert whitening_blocks(ConditionLayout(("side",), 8, 10, vlm=(20, 32))) == [(0, 32)]
    scene = ConditionLayout((), 8, 10, scene=(6, 6))
    assert whitening_blocks(scene, ["kind", "text:0", "text:1", "text:2", "instruction", "valid"]) == [(1, 4)]
    assert whitening_blocks(scene, ["kind", "role:target", "x", "y", "valid"]) == []


def test_fitted_blocks_are_centred_and_decorrelated_where_tokens_carry_them():
    g = torch.Generator().manual_seed(0)
    mix = torch.randn(4, 4, generator=g) * torch.tensor([5.0, 1.0, 0.5, 0.2])
    cond = torch.zeros(2, 300, 10)
    cond[0, :, :4] = torch.randn(300, 4, generator=g) @ mix + 3    # "frame" tokens: block [0, 4)
    cond[1, :, 4:9] = torch.randn(300, 5, generator=g) * torch.tensor([10.0, 1, 1, 1, 1]) - 2   # "text" tokens
    cond[..., 9] = 1                                                 # a source flag, never whitened
    mask = torch.ones(2, 300, dtype=torch.bool)
    mask[0, 200:] = False                                            # padding does not enter the statistics
    enc = CondEncoder(10, 0, 2, whiten=True)
    assert torch.equal(enc.whitened(cond), cond)                     # the identity until fitted
    report = enc.fit_whitening([(cond[:, :150], mask[:, :150]), (cond[:, 150:], mask[:, 150:])], [(0, 4), (4, 9)],
                               shrink=1e-6)
    assert [b["tokens"] for b in report["blocks"]] == [200, 300]
    out = enc.whitened(cond)
    frames, text = out[0, :200, :4], out[1, :, 4:9]
    torch.testing.assert_close(frames.mean(0), torch.zeros(4), atol=1e-4, rtol=0)
    torch.testing.assert_close(torch.cov(frames.T, correction=0), torch.eye(4), atol=1e-3, rtol=0)
    torch.testing.assert_close(torch.cov(text.T, correction=0), torch.eye(5), atol=1e-3, rtol=0)
    assert (out[0, :, 4:9] == 0).all() and (out[1, :, :4] == 0).all()   # a block a token lacks stays zero
    assert torch.equal(out[..., 9], cond[..., 9])
    torch.testing.assert_close(enc(cond, mask), enc.norm(out))   # the forward pass reads the whitened tokens
    assert torch.equal(enc.whitened(torch.zeros(1, 3, 10)), torch.zeros(1, 3, 10))   # all-zero padding rows too
    # shrinkage: a direction the data does not span is not blown up
    flat = torch.zeros(1, 50, 10)
    flat[0, :, 0] = torch.randn(50, generator=g)
    flat[0, :, 1] = 1e-4 * torch.randn(50, generator=g)
    enc.fit_whitening([(flat, torch.ones(1, 50, dtype=torch.bool))], [(0, 4)], shrink=0.1)
    assert enc.white_matrix[1, 1] < 10 and 0.5 < float(enc.white_matrix[0, 0] ** 2 * flat[0, :, 0].var()) < 1.1
    with pytest.raises(ValueError, match="too few"):
        enc.fit_whitening([(torch.zeros(1, 4, 10), torch.ones(1, 4, dtype=torch.bool))], [(0, 4)])
    with pytest.raises(ValueError, match="without whitening"):
        CondEncoder(10, 0, 2).fit_whitening([], [(0, 4)])


def test_the_trainer_fits_it_once_and_the_policy_acts_through_it(data, tmp_path):
    base = {"preset": "tiny", "batch_size": 4, "num_workers": 0, "ema": 0.9, "data": [{"path": str(data)}],
            "arch": {"cond_whiten": True}, "out": str(tmp_path / "run"), "ckpt_every": 2}
    t = Trainer(load(base={**base, "steps": 2}))
    enc = t.model.enc.cond
    lay = t.spec.layout
    assert [b["channels"] for b in t.whitening["blocks"]] == [[0, lay.vision_dim],
                                                              [lay.vision_dim, lay.vision_dim + lay.text_dim]]
    fitted = {k: v.clone() for k, v in t.model.state_dict().items() if ".white_" in k}
    assert not torch.equal(fitted["enc.cond.white_matrix"], torch.eye(lay.dim))
    assert all(torch.equal(t.ema[k], v) for k, v in fitted.items())   # the EMA starts from the fitted buffers
    t.fit()
    ckpt = checkpoint.checkpoints(tmp_path / "run")[-1]
    assert checkpoint.load_meta(ckpt)["whitening"] == t.whitening
    for ema in (False, True):
        saved = checkpoint.load_weights(ckpt, ema=ema)
        assert all(torch.equal(saved[k], v) for k, v in fitted.items())   # fixed: training does not move it
    # resuming keeps the fitted transform (it is not refitted on the resumed run's data position)
    r = Trainer(load(base={**base, "steps": 4}), resume=True)
    assert all(torch.equal(r.model.state_dict()[k], v) for k, v in fitted.items()) and r.whitening == t.whitening
    policy = Policy.load(tmp_path / "run")
    assert torch.equal(policy.model.enc.cond.white_matrix, fitted["enc.cond.white_matrix"])
    key, m = next(iter(members(data).items()))
    images = {cam: decode_jpeg(m[f"{cam}.jpg"]) for cam in policy.cameras}
    chunk = policy.act(images, np.zeros(8, np.float32), "pick up the cube")
    assert chunk.shape == (policy.chunk, 8) and np.isfinite(chunk).all()
    assert enc.whiten and not Trainer(load(base={**base, "arch": {}, "out": str(tmp_path / "plain"),
                                                 "steps": 1})).model.enc.cond.whiten
