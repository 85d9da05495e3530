"""bench/binding_probe.py: the first frames it records, the cells it reads, the choice its answers imply, and
every reader trained a few steps end to end (on two layouts per task, rendered here)."""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bp():
    sys.path.insert(0, str(REPO / "bench"))
    spec = importlib.util.spec_from_file_location("binding_probe", REPO / "bench" / "binding_probe.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cells_are_area_averages_in_row_major_order(bp):
    frames = np.zeros((1, 2, 8, 8, 3), np.uint8)
    frames[0, 1, :4, 4:] = 255   # camera 1, top-right quarter white
    c = bp.cells(frames, grid=2, pool=2)
    assert c.shape == (1, 2 * 4, 3 * 2 * 2)
    np.testing.assert_allclose(c[0, :4], -1.0)   # camera 0 black
    np.testing.assert_allclose(c[0, 4 + 1], 1.0)   # camera 1, cell (row 0, col 1)
    np.testing.assert_allclose(c[0, [4, 6, 7]], -1.0)


def test_the_choice_of_an_answer_is_the_nearest_candidate_or_the_one_its_way_points_at(bp):
    d = {"xy": [np.array([[0.5, 0.2], [0.5, -0.2]], np.float32)] * 2, "named": np.array([0, 1]),
         "tcp": np.zeros((2, 4, 2), np.float32)}
    d["tcp"][0, 1:] = [[0.05, 0.02], [0.1, 0.04], [0.2, 0.08]]   # toward candidate 0
    d["tcp"][1, 1:] = [[0.05, -0.02], [0.1, -0.04], [0.2, -0.08]]   # toward candidate 1
    np.testing.assert_array_equal(bp.chosen(d, bp.answer(d, "named"), "named"), [0, 1])
    np.testing.assert_array_equal(bp.chosen(d, bp.answer(d, "way8"), "way8"), [0, 1])
    np.testing.assert_array_equal(bp.chosen(d, -bp.answer(d, "way4"), "way4"), [1, 0])
    with pytest.raises(SystemExit, match="K is one of"):
        bp.answer(d, "way5")


def test_every_reader_trains_and_scores_on_recorded_first_frames(bp, tmp_path, monkeypatch, capsys):
    out = tmp_path / "probe.json"
    args = ["binding_probe.py", "--layouts", "2", "--test", "2", "--steps", "2", "--batch", "4", "--frame-size", "32",
            "--shift", "2",   # the raw-frame readers train on shifted frames
            "--readers", "set,fuse,film,keypoints,keypoints_film,policy,policy_nofilm", "--cache", str(tmp_path / "cache"),
            "--out", str(out)]
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setattr(sys, "argv", args)
    assert bp.main() == 0
    got = json.loads(out.read_text())
    assert len(got) == 7
    for key, r in got.items():
        assert 0 <= r["choice"] <= 1 and len(r["per_task"]) == 6 and r["layouts_per_task"] == 2, key
        assert key.endswith("-shift2") and r["shift"] == 2, key
    z = np.load(tmp_path / "cache" / "open_drawer-0-2.npz")
    assert z["frames"].shape == (2, 2, 96, 96, 3) and z["tcp"].shape == (2, 1 + len(bp.HINDSIGHT), 2)
    assert all("drawer" in t for t in z["text"]) and set(z["named"]) <= {0, 1}
    # the expert heads for the named drawer: its way after 16 steps points at it
    d = {"xy": list(z["xy"]), "named": z["named"], "tcp": z["tcp"]}
    np.testing.assert_array_equal(bp.chosen(d, bp.answer(d, "way16"), "way16"), z["named"])
    # finished readers are skipped on a second run
    capsys.readouterr()
    assert bp.main() == 0
    assert json.loads(out.read_text()) == got


def test_a_trained_run_is_scored_open_loop_with_its_condition_head(bp, tmp_path, monkeypatch):
    from pipelines.config import load
    from pipelines.train import Trainer
    from test_pipeline_data import build

    data = build(tmp_path / "cart", "dustbench_cartesian", episodes=2, frames=10)
    run = tmp_path / "run"
    Trainer(load(base={"preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0, "out": str(run),
                       "data": [{"path": str(data)}], "frames": "patches", "frame_size": 96, "patch_grid": 4,
                       "patch_pool": 6, "arch": {"cond_aux": 0.5}})).fit()
    out = tmp_path / "probe.json"
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setattr(sys, "argv", ["binding_probe.py", "--readers", "", "--test", "1", "--policy", str(run),
                                      "--cache", str(tmp_path / "cache"), "--out", str(out)])
    assert bp.main() == 0
    (key, got), = json.loads(out.read_text()).items()
    assert key == "policy-run-way4-t1" and got["way_step"] == 4
    for name in ("policy", "head"):   # the sampled chunk's way, and the condition regression head's
        assert 0 <= got[name]["choice"] <= 1 and len(got[name]["per_task"]) == 6, name
    assert bp.main() == 0 and json.loads(out.read_text())[key] == got   # kept, not scored again
