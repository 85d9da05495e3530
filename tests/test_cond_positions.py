"""cond_positions: the condition's frame tokens get their grid cell's position (blocks.CondEncoder), end to end:
the module (which rows move, and that attention over the condition then tells two cells apart), the trainer's
refusal without frame tokens, init_from a run without it, and the Policy acting through it."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dust_model import build as build_model, preset
from dust_model.blocks import CondEncoder
from pipelines.config import ConfigError, load
from pipelines.policy import Policy
from pipelines.train import Trainer
from test_cond_film import acts_on_a_sample, condition, layout
from test_pipeline_data import build


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return build(tmp_path_factory.mktemp("positions") / "franka", episodes=2, frames=12)


def test_only_the_frame_rows_get_positions_each_by_its_cell():
    torch.manual_seed(0)
    grid, cams, d = 2, 2, 12
    plain, placed = CondEncoder(d, 0, 2), CondEncoder(d, 0, 2, pos_cameras=cams, grid=grid)
    placed.norm.load_state_dict(plain.norm.state_dict())
    cond = torch.randn(3, cams * grid * grid + 2, d)
    mask = torch.ones(3, cond.shape[1], dtype=torch.bool)
    a, b = plain(cond, mask), placed(cond, mask)
    moved = (a - b).abs().amax((0, 2)) > 1e-6
    assert moved[:cams * grid * grid].all() and not moved[cams * grid * grid:].any()   # text rows untouched
    shift = (b - a)[0]
    torch.testing.assert_close(shift[:grid * grid], shift[grid * grid:2 * grid * grid])   # cameras share the grid
    assert len({tuple(r.round(decimals=4).tolist()) for r in shift[:grid * grid]}) == grid * grid   # one per cell
    # the same token in two cells: without positions the condition rows are identical, with them they differ
    same = torch.randn(1, 1, d).expand(1, cams * grid * grid, d).contiguous()
    m = torch.ones(1, same.shape[1], dtype=torch.bool)
    assert torch.allclose(plain(same, m)[0, 0], plain(same, m)[0, 1])
    assert not torch.allclose(placed(same, m)[0, 0], placed(same, m)[0, 1])


def test_every_model_learns_the_positions_from_the_loss():
    cfg = preset("tiny", vision_dim=8, cond_dim=8 + 10 + 3, cond_pos_cameras=2)
    lay = layout(cfg)
    for name in ("dust", "groot_dit", "flare"):
        torch.manual_seed(0)
        model = build_model(name, cfg)
        for p in model.parameters():   # open AdaLN-Zero's gates so the condition reaches the loss
            p.data.add_(0.05 * torch.randn_like(p))
        cond, mask = condition(lay, np.random.default_rng(1).normal(size=(2, lay.text_dim)).astype(np.float32), 2)
        batch = {"cond": cond, "cond_mask": mask, "state": torch.randn(2, cfg.state_dim),
                 "state_mask": torch.ones(2, cfg.state_dim, dtype=torch.bool),
                 "action": torch.randn(2, cfg.chunk, cfg.action_dim),
                 "action_mask": torch.ones(2, cfg.chunk, cfg.action_dim, dtype=torch.bool),
                 "future": torch.randn(2, cfg.vision_tokens, cfg.vision_dim),
                 "future_mask": torch.ones(2, dtype=torch.bool), "embodiment": torch.zeros(2, dtype=torch.long)}
        loss = model.loss(batch, generator=torch.Generator().manual_seed(0))[0]
        loss.backward()
        assert model.enc.cond.pos.weight.grad.abs().sum() > 0, name


def test_a_positions_run_trains_acts_and_starts_them_fresh_from_a_run_without(data, tmp_path):
    base = {"preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0, "data": [{"path": str(data)}]}
    Trainer(load(base={**base, "out": str(tmp_path / "plain")})).fit()
    Trainer(load(base={**base, "out": str(tmp_path / "pos"), "cond_positions": True})).fit()
    policy = Policy.load(tmp_path / "pos")
    assert policy.cfg.cond_pos_cameras == len(policy.cameras) and policy.model.enc.cond.pos_rows > 0
    acts_on_a_sample(policy, data)
    # init_from a run without positions: every weight it has loads; the positions' map starts fresh
    t = Trainer(load(base={**base, "out": str(tmp_path / "ft"), "cond_positions": True,
                           "init_from": str(tmp_path / "plain")}))
    head, got = Policy.load(tmp_path / "plain").model.state_dict(), t.model.state_dict()
    assert all(torch.equal(got[k], v) for k, v in head.items()) and "enc.cond.pos.weight" in got
    with pytest.raises(Exception, match="cond_pos_cameras"):   # the other way round the head differs: refused
        Trainer(load(base={**base, "out": str(tmp_path / "back"), "init_from": str(tmp_path / "pos")}))
    with pytest.raises(ConfigError, match="cond_positions gives the frozen tower's frame tokens their grid cell"):
        Trainer(load(base={**base, "out": str(tmp_path / "kp"), "cond_positions": True, "frames": "learned"}))
