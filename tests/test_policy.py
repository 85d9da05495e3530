"""pipelines/policy.py: the inference path sees what training saw, acts in robot units, reproducibly."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dustdata.samples import decode_jpeg
from pipelines.config import load
from pipelines.data import MixtureSpec, make_loader
from pipelines.policy import Policy, PolicyError
from pipelines.train import Trainer
from test_pipeline_data import build, members


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("policy")
    data = build(root / "franka", episodes=2, frames=12)
    cfg = load(base={"out": str(root / "run"), "preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0,
                     "vision_grid": 4, "data": [{"path": str(data)}]})
    Trainer(cfg).fit()
    return root / "run", data


def test_live_condition_equals_the_training_condition(run):
    run_dir, data = run
    policy = Policy.load(run_dir)
    spec = MixtureSpec.from_config([{"path": str(data)}], vision_grid=4, max_text_tokens=16)
    batch = next(iter(make_loader(spec, 2, num_workers=0, seed=0)))
    key = batch["keys"][0]
    m = members(data)[key]
    images = {cam: decode_jpeg(m[f"{cam}.jpg"]) for cam in policy.cameras}
    cond, mask = policy.condition(images, m["instruction.txt"].decode())
    assert np.array_equal(mask, batch["cond_mask"][0].numpy())
    assert np.allclose(cond, batch["cond"][0].numpy(), atol=1e-6)


def test_act_is_reproducible_and_in_robot_units(run):
    run_dir, data = run
    policy = Policy.load(run_dir)
    assert policy.embodiments == ["franka_fr3_joint"] and policy.chunk == 16
    images = {cam: np.full((48, 64, 3), 100, np.uint8) for cam in policy.cameras}
    state = np.zeros(8, np.float32)
    policy.reset(3)
    a = policy.act(images, state, "pick up the cube")
    policy.reset(3)
    b = policy.act(images, state, "pick up the cube", steps=4)
    c = policy.act(images, state, "pick up the cube", steps=4)
    assert a.shape == (16, 8) and np.array_equal(a, b) and not np.array_equal(b, c)
    assert set(np.unique(a[:, 7])) <= {0.0, 1.0}   # the binary gripper comes back as a command
    stats = json.loads((data / "stats.json").read_text())["embodiments"]["franka_fr3_joint"]["action"]
    lo, hi = np.array(stats["min"][:7]), np.array(stats["max"][:7])
    # de-normalized: the untrained model's [-few, few] maps around the joints' range, not around 0
    assert np.all(np.abs(a[:, :7].mean(0) - (lo + hi) / 2) < 5 * (hi - lo) + 1e-6)
    assert policy.last_nfe == 4
    policy.act(images, state, "pick up the cube", steps=2, q=3)
    assert policy.last_nfe == 6


def test_refusals(run, tmp_path):
    import shutil

    from pipelines import checkpoint

    run_dir, _ = run
    policy = Policy.load(run_dir)
    with pytest.raises(PolicyError, match="cannot act for 'widowx_bridge'"):
        policy.act({"side": np.zeros((8, 8, 3), np.uint8)}, np.zeros(7), "x", embodiment="widowx_bridge")
    with pytest.raises(PolicyError, match="no image for any of the policy's cameras"):
        policy.act({"top": np.zeros((8, 8, 3), np.uint8)}, np.zeros(8), "x")
    other = tmp_path / "run"
    shutil.copytree(run_dir, other)
    meta_path = checkpoint.resolve(other) / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["embedder"]["weights_sha256"] = "0" * 64   # as if embedded by another tower
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(PolicyError, match="weights differ from the tower"):
        Policy.load(other)
