"""action_frame = "relative": chunk rows taken relative to the state they start from, end to end
(dustdata stats, the Normalizer, the loader, training and the Policy)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dustdata import stats as dstats
from dustdata.embodiment import Embodiment
from dustdata.samples import decode_npy
from pipelines.config import load
from pipelines.data import LoaderError, MixtureSpec
from pipelines.normalize import Normalizer
from pipelines.policy import Policy
from pipelines.train import Trainer
from test_pipeline_data import build, members, take

FRANKA = "franka_fr3_joint"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return build(tmp_path_factory.mktemp("frame") / "franka", episodes=2, frames=12)


def test_pairs_are_the_same_named_absolute_fields_and_never_a_binary_command():
    assert Embodiment.resolve(FRANKA).relative_index() == [0, 1, 2, 3, 4, 5, 6, -1]
    assert Embodiment.resolve("dustbench_cartesian").relative_index() == [0, 1, 2, -1]
    assert Embodiment.resolve("video_only").relative_index() == []


def test_stats_hold_every_real_chunk_row_minus_its_state(data):
    s = json.loads((data / "stats.json").read_text())["embodiments"][FRANKA]["action_relative"]
    rows = []
    for m in members(data).values():
        state, chunk, mask = (decode_npy(m[x]) for x in ("state.npy", "action.npy", "action_mask.npy"))
        rel = chunk.astype(np.float64)
        rel[:, :7] -= state[:7]
        rows.append(rel[mask.astype(bool)])
    rows = np.concatenate(rows)
    assert s["count"] == len(rows) and s["state_index"] == [0, 1, 2, 3, 4, 5, 6, -1]
    np.testing.assert_allclose(s["mean"], rows.mean(0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(s["min"], rows.min(0), rtol=1e-6, atol=1e-9)


def test_the_normalizer_round_trips_through_the_state(data):
    emb = Embodiment.resolve(FRANKA)
    st = json.loads((data / "stats.json").read_text())["embodiments"]
    norm = Normalizer.from_dict(Normalizer.from_stats({FRANKA: emb}, st, "relative").to_dict())   # as a run stores it
    rng = np.random.default_rng(0)
    state = rng.uniform(-1, 1, (5, 8)).astype(np.float32)
    chunk = state[:, None, :] + rng.normal(0, 0.05, (5, 16, 8)).astype(np.float32)
    chunk[..., 7] = rng.integers(0, 2, (5, 16))
    _, n = norm.normalize(FRANKA, state, chunk)
    back = norm.denormalize_action(FRANKA, n, state)
    np.testing.assert_allclose(back, chunk, atol=1e-5)
    # one sample at a time, as the Policy does
    np.testing.assert_allclose(norm.denormalize_action(FRANKA, n[2], state[2]), chunk[2], atol=1e-5)
    with pytest.raises(ValueError, match="relative to the state; pass state="):
        norm.denormalize_action(FRANKA, n)
    absolute = Normalizer.from_stats({FRANKA: emb}, st)
    assert not absolute.relative(FRANKA) and norm.relative(FRANKA)


def test_the_loader_serves_relative_chunks_and_the_policy_acts_in_absolute_units(data, tmp_path):
    rel = MixtureSpec.from_config([{"path": str(data)}], action_frame="relative")
    ab = MixtureSpec.from_config([{"path": str(data)}])
    assert rel.fingerprint != ab.fingerprint
    batch = take(rel, 1, batch_size=8)[0]
    m = members(data)
    for i, key in enumerate(batch["keys"]):
        state, chunk = decode_npy(m[key]["state.npy"]), decode_npy(m[key]["action.npy"])
        _, want = rel.normalizer.normalize(FRANKA, state, chunk)
        np.testing.assert_allclose(batch["action"][i, :, :8].numpy(), want, atol=1e-6)
        got = rel.normalizer.denormalize_action(FRANKA, batch["action"][i].numpy(), state)
        np.testing.assert_allclose(got[:, :7], chunk[:, :7], atol=1e-4)

    cfg = load(base={"out": str(tmp_path / "run"), "preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0,
                     "action_frame": "relative", "data": [{"path": str(data)}]})
    Trainer(cfg).fit()
    policy = Policy.load(tmp_path / "run")
    images = {cam: np.full((48, 64, 3), 90, np.uint8) for cam in policy.cameras}
    state = np.full(8, 0.3, np.float32)
    assert np.isfinite(policy.act(images, state, "pick up the cube")).all()
    # whatever the model says, the chunk comes back planned from the state it was asked at
    zeros = torch.zeros(1, policy.chunk, policy.cfg.action_dim)
    policy.model.sample = lambda batch, **kw: {"action": zeros.expand(len(batch["cond"]), -1, -1), "nfe": 0}
    a, b = policy.act(images, np.zeros(8, np.float32), "x"), policy.act(images, state, "x")
    np.testing.assert_allclose(b[:, :7] - a[:, :7], 0.3, atol=1e-5)
    np.testing.assert_array_equal(a[:, 7], b[:, 7])
    np.testing.assert_allclose(b, policy.normalizer.denormalize_action(FRANKA, zeros[0].numpy(), state), atol=1e-6)


def test_a_dataset_without_relative_statistics_is_refused(data, tmp_path):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(data, old)
    st = json.loads((old / "stats.json").read_text())
    for e in st["embodiments"].values():
        e.pop("action_relative", None)
    dstats.write(old, st)
    with pytest.raises(LoaderError, match="no relative action statistics.*re-run `dustdata stats"):
        MixtureSpec.from_config([{"path": str(old)}], action_frame="relative")
    with pytest.raises(Exception, match="action_frame must be"):
        load(base={"out": "x", "action_frame": "delta", "data": [{"path": str(old)}]})


def test_action_norm_maps_every_continuous_action_dim_one_way_and_keeps_the_gripper_binary(data, tmp_path):
    emb = Embodiment.resolve(FRANKA)
    st = json.loads((data / "stats.json").read_text())["embodiments"]
    rel = st[FRANKA]["action_relative"]
    spec = Normalizer.from_stats({FRANKA: emb}, st, "relative")
    z = Normalizer.from_dict(Normalizer.from_stats({FRANKA: emb}, st, "relative", "mean_std").to_dict())
    assert spec.embodiments[FRANKA]["action"]["norm"] == ["min_max"] * 7 + ["binary"]
    assert z.embodiments[FRANKA]["action"]["norm"] == ["mean_std"] * 7 + ["binary"]
    assert z.embodiments[FRANKA]["state"] == spec.embodiments[FRANKA]["state"]   # the state keeps the schema's
    rng = np.random.default_rng(1)
    state = rng.uniform(-1, 1, (6, 8)).astype(np.float32)
    chunk = state[:, None, :] + rng.normal(0, 0.05, (6, 16, 8)).astype(np.float32)
    chunk[..., 7] = rng.integers(0, 2, (6, 16))
    _, n = z.normalize(FRANKA, state, chunk)
    want = (chunk[..., :7] - state[:, None, :7] - np.float32(rel["mean"][:7])) / np.float32(rel["std"][:7])
    np.testing.assert_allclose(n[..., :7], want, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(n[..., 7], 2 * chunk[..., 7] - 1)
    np.testing.assert_allclose(z.denormalize_action(FRANKA, n, state), chunk, atol=1e-5)
    q = Normalizer.from_stats({FRANKA: emb}, st, "relative", "q99")
    _, nq = q.normalize(FRANKA, state, chunk + np.float32(10) * (np.arange(8) < 7))   # far outside q01..q99: clipped
    assert np.abs(nq).max() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="action_norm must be one of"):
        Normalizer.from_stats({FRANKA: emb}, st, "relative", "zscore")

    # a run trained with it stores the map, and its policy acts in the robot's units through it
    a = MixtureSpec.from_config([{"path": str(data)}], action_frame="relative", action_norm="mean_std")
    b = MixtureSpec.from_config([{"path": str(data)}], action_frame="relative")
    assert a.fingerprint != b.fingerprint
    assert b.fingerprint == MixtureSpec.from_config([{"path": str(data)}], action_frame="relative",
                                                    action_norm="spec").fingerprint
    cfg = load(base={"out": str(tmp_path / "run"), "preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0,
                     "action_frame": "relative", "action_norm": "mean_std", "data": [{"path": str(data)}]})
    Trainer(cfg).fit()
    policy = Policy.load(tmp_path / "run")
    assert policy.normalizer.embodiments[FRANKA]["action"]["norm"] == ["mean_std"] * 7 + ["binary"]
    zeros = torch.zeros(1, policy.chunk, policy.cfg.action_dim)
    policy.model.sample = lambda batch, **kw: {"action": zeros.expand(len(batch["cond"]), -1, -1), "nfe": 0}
    images = {cam: np.full((48, 64, 3), 90, np.uint8) for cam in policy.cameras}
    s = np.full(8, 0.3, np.float32)
    # a zero sample is the mean offset from the state
    got = policy.act(images, s, "x")[:, :7]
    np.testing.assert_allclose(got, np.broadcast_to(0.3 + np.asarray(rel["mean"][:7]), got.shape), atol=1e-5)
    with pytest.raises(Exception, match="action_norm must be one of"):
        load(base={"out": "x", "action_norm": "zscore", "data": [{"path": str(data)}]})
