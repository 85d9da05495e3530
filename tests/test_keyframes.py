"""keyframe_weight: the action loss weighted by what a sample's state leaves unexplained (pipelines/keyframes.py)."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from dust_model.flow import action_mse, masked_mse
from pipelines.config import ConfigError, load
from pipelines.keyframes import _errors, keyframe_weights, start_weights
from pipelines.train import Trainer
from test_pipeline_data import build, members


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return build(tmp_path_factory.mktemp("keyframes") / "franka", episodes=3, frames=10)


def test_a_choice_the_state_cannot_tell_weighs_more_than_a_continuation_it_can():
    # 8 episodes that all start from the same state and go left or right: at t = 0 the state says nothing of
    # the direction; from t = 1 on the state (already left or right) gives it away
    rng = np.random.default_rng(0)
    states, actions, episodes = [], [], []
    for e in range(8):
        side = 1.0 if e % 2 else -1.0
        for t in range(6):
            states.append([side * 0.1 * t + rng.normal(0, 1e-3), 0.0])
            actions.append([side, side])
            episodes.append(e)
    err = _errors(np.array(states, np.float32), np.array(actions, np.float32), np.array(episodes), k=3)
    t = np.tile(np.arange(6), 8)
    assert err[t == 0].min() > 10 * err[t > 0].max()
    # neighbours come from other episodes: one episode alone has none to copy
    with pytest.raises(ValueError, match="at least two episodes"):
        _errors(np.zeros((3, 2), np.float32), np.zeros((3, 2), np.float32), np.zeros(3, np.int64), k=2)


def test_weights_cover_every_sample_average_one_and_are_uniform_at_power_zero(data):
    w, summary = keyframe_weights([data], power=1.0, k=4)
    assert set(w) == set(members(data)) and summary["samples"] == len(w)
    assert np.mean(list(w.values())) == pytest.approx(1.0) and min(w.values()) >= 0
    assert set(summary["mean_by_t"]) <= {str(t) for t in range(10)}
    flat, _ = keyframe_weights([data], power=0.0, k=4)
    assert all(v == pytest.approx(1.0) for v in flat.values())
    with pytest.raises(ValueError, match="occurs in two datasets"):
        keyframe_weights([data, data], power=1.0)
    with pytest.raises(ValueError, match=">= 0"):
        keyframe_weights([data], power=-1.0)


def test_the_weighted_loss_is_the_per_sample_weighted_mean():
    pred, target = torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    mask = torch.ones(3, 4, 2, dtype=torch.bool)
    w = torch.tensor([1.0, 0.0, 3.0])
    per = ((pred - target) ** 2).mean((1, 2))
    torch.testing.assert_close(masked_mse(pred, target, mask, w), (per * w).sum() / w.sum())
    torch.testing.assert_close(masked_mse(pred, target, mask, torch.ones(3)), masked_mse(pred, target, mask))


def test_the_action_loss_counts_each_sample_by_its_steps_not_by_its_embodiments_action_width():
    # a 30-dim hand and a 4-dim arm (padded to 32 dims): each sample weighs the same, where a mean over elements
    # would give the hand 7.5 times the arm's weight; a trimmed step drops out of its sample only
    pred, target = torch.randn(2, 4, 32), torch.randn(2, 4, 32)
    mask = torch.zeros(2, 4, 32, dtype=torch.bool)
    mask[0, :, :30], mask[1, :, :4] = True, True
    err = (pred - target) ** 2
    hand, arm = err[0, :, :30].mean(), err[1, :, :4].mean()
    torch.testing.assert_close(action_mse(pred, target, mask), (hand + arm) / 2)
    assert not torch.allclose(masked_mse(pred, target, mask), (hand + arm) / 2)
    mask[1, 3] = False   # the arm's last step masked (action_trim_end): its 3 steps against the hand's 4
    arm = err[1, :3, :4].mean()
    torch.testing.assert_close(action_mse(pred, target, mask), (4 * hand + 3 * arm) / 7)
    w = torch.tensor([2.0, 1.0])   # with per-sample weights, as masked_mse's
    torch.testing.assert_close(action_mse(pred, target, mask, w), (2 * 4 * hand + 3 * arm) / 11)
    # one embodiment: the mean over elements, as before
    full = torch.ones(2, 4, 32, dtype=torch.bool)
    torch.testing.assert_close(action_mse(pred, target, full), masked_mse(pred, target, full))
    assert action_mse(pred, target, torch.zeros_like(full)) == 0


def test_a_keyframe_run_feeds_each_batch_its_weights_and_records_them(data, tmp_path):
    base = {"preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0, "data": [{"path": str(data)}]}
    t = Trainer(load(base={**base, "out": str(tmp_path / "run"), "keyframe_weight": 1.0}))
    batch, _ = t._batch(iter(t.loader))
    np.testing.assert_allclose(batch["weight"].numpy(), [t.keyframes[k] for k in batch["keys"]], rtol=1e-6)
    t.fit()
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["config"]["keyframe_weight"] == 1.0 and run["keyframes"]["samples"] == len(members(data))
    plain = Trainer(load(base={**base, "out": str(tmp_path / "plain")}))
    assert plain.keyframes is None and "weight" not in plain._batch(iter(plain.loader))[0]
    # a dataset listed twice (a `starts` entry beside its whole entry) is weighted once; a copy of it is refused
    starts = Trainer(load(base={**base, "out": str(tmp_path / "starts"), "keyframe_weight": 1.0,
                                "data": [{"path": str(data)}, {"path": str(data), "starts": 2}]}))
    assert starts.keyframes == pytest.approx(t.keyframes)
    batch, _ = starts._batch(iter(starts.loader))
    np.testing.assert_allclose(batch["weight"].numpy(), [t.keyframes[k] for k in batch["keys"]], rtol=1e-6)
    shutil.copytree(data, tmp_path / "copy")
    with pytest.raises(ConfigError, match="occurs in two datasets"):
        Trainer(load(base={**base, "out": str(tmp_path / "twice"), "keyframe_weight": 1.0,
                           "data": [{"path": str(data)}, {"path": str(tmp_path / "copy")}]}))


def test_start_weights_put_the_first_steps_of_every_episode_at_the_given_weight(data, tmp_path):
    w, summary = start_weights([data], steps=2, weight=5.0)
    assert set(w) == set(members(data)) and np.mean(list(w.values())) == pytest.approx(1.0)
    t = {k: json.loads(m["meta.json"])["t"] for k, m in members(data).items()}
    first = [w[k] for k in w if t[k] < 2]
    later = [w[k] for k in w if t[k] >= 2]
    assert first and later and np.allclose(first, 5 * later[0]) and np.allclose(later, later[0])
    assert summary["share_of_first_steps"] == pytest.approx(sum(first) / sum(w.values()), abs=1e-4)
    with pytest.raises(ValueError, match="start_weight must be > 0"):
        start_weights([data], steps=0, weight=5.0)
    # the trainer feeds them as it feeds keyframe weights; with both, their product at mean 1
    base = {"preset": "tiny", "steps": 1, "batch_size": 4, "num_workers": 0, "data": [{"path": str(data)}]}
    s = Trainer(load(base={**base, "out": str(tmp_path / "start"), "start_weight": 5.0, "start_steps": 2}))
    assert s.keyframes == pytest.approx(w) and s.keyframe_summary["start_steps"] == 2
    both = Trainer(load(base={**base, "out": str(tmp_path / "both"), "start_weight": 5.0, "start_steps": 2,
                              "keyframe_weight": 1.0}))
    kf, _ = keyframe_weights([data], power=1.0)
    prod = {k: kf[k] * w[k] for k in w}
    mean = np.mean(list(prod.values()))
    assert both.keyframes == pytest.approx({k: v / mean for k, v in prod.items()})
    assert "power" in both.keyframe_summary and "start_weight" in both.keyframe_summary
    with pytest.raises(ConfigError, match="start_steps >= 1"):
        load(base={**base, "out": "x", "start_weight": 2.0, "start_steps": 0})
