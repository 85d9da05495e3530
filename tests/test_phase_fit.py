"""bench/phase_fit.py: a trained run's open-loop error by task and phase, with another sample's frames beside it;
pooled over every sample it is bench/diagnose.py's open-loop stage."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
import phase_fit  # noqa: E402


def test_a_task_is_the_uid_without_its_index_and_hash_and_a_phase_a_step_range():
    assert phase_fit.task_of("pick_place_bowl_00012_4b0c9710d8_7") == "pick_place_bowl"
    assert phase_fit.task_of("synthetic_000_00001_3") == "synthetic"
    assert phase_fit.task_of("episode_3") == "episode"
    assert phase_fit.episode_task("stack_cube_00003_0a1b") == "stack_cube" and phase_fit.episode_task("ep") == "ep"
    assert [phase_fit.phase_of(t, [4, 14]) for t in (0, 3, 4, 13, 14, 40)] == \
        ["t0-3", "t0-3", "t4-13", "t4-13", "t14+", "t14+"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from pipelines.config import load
    from pipelines.train import Trainer
    from test_pipeline_data import build

    root = tmp_path_factory.mktemp("fit")
    data = build(root / "cart", "dustbench_cartesian", episodes=2, frames=10)
    run = root / "run"
    Trainer(load(base={"preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0, "out": str(run),
                       "data": [{"path": str(data)}], "frames": "patches", "frame_size": 32, "patch_grid": 2,
                       "patch_pool": 4, "action_frame": "relative"})).fit()
    return run, data


def test_the_fit_is_split_by_task_and_phase_and_pools_to_the_open_loop_stage(trained, tmp_path):
    run, data = trained
    got = phase_fit.measure(run, data, per_task=64, bins=[3, 6], seed=3)
    fit = got["fit"]
    assert set(fit) == {"synthetic", "all"} and got["samples"] == 64
    assert set(fit["all"]) == {"t0-2", "t3-5", "t6+", "all"}
    cells = [fit["all"][p] for p in ("t0-2", "t3-5", "t6+")]
    whole = fit["all"]["all"]
    assert sum(c["samples"] for c in cells) == whole["samples"] == 64
    # the pooled error is the value-weighted mean of the phases'; the task's is the whole's (one task)
    assert whole["own_frames"] == pytest.approx(sum(c["own_frames"] * c["values"] for c in cells) / whole["values"],
                                                rel=1e-3)
    assert fit["synthetic"]["all"] == whole
    for c in (*cells, whole):
        assert c["own_frames"] > 0 and c["other_frames"] > 0
        assert c["ratio"] == pytest.approx(c["other_frames"] / c["own_frames"], rel=1e-2)
        assert len(c["per_dim"]) == 4   # the gantry's x, y, z and gripper
        assert len(c["sign_wrong"]) == 1 and 0 <= c["sign_wrong"][0] <= 1   # its gripper command is binary
    # bench/diagnose.py's open-loop stage is the same measure over every sample of its 30 batches
    import diagnose

    mse = diagnose.open_loop(tmp_path, run, data, batches=2)
    assert mse == pytest.approx(phase_fit.measure(run, data, per_task=64, seed=3)["fit"]["all"]["all"]["own_frames"],
                                rel=1e-3)


def test_held_out_demos_are_scored_in_the_runs_own_units(trained, tmp_path):
    """Demos the run never saw carry their own statistics; the policy's units are its training data's, so the
    score must not move when only a dataset's stats.json differs."""
    import shutil

    run, data = trained
    held = tmp_path / "held"
    shutil.copytree(data, held)
    stats = json.loads((held / "stats.json").read_text())
    for e in stats["embodiments"].values():
        for part in ("action", "action_relative", "state"):
            for lo, hi in (("min", "max"), ("q01", "q99")):   # every range three times as wide, the std too
                e[part][lo], e[part][hi] = [2 * a - b for a, b in zip(e[part][lo], e[part][hi])], \
                    [2 * b - a for a, b in zip(e[part][lo], e[part][hi])]
            e[part]["std"] = [3.0 * v for v in e[part]["std"]]
    (held / "stats.json").write_text(json.dumps(stats))
    assert phase_fit.measure(run, held, per_task=32, seed=3)["fit"] == \
        phase_fit.measure(run, data, per_task=32, seed=3)["fit"]


def test_the_cli_scores_named_tasks_alone_and_refuses_what_it_cannot_read(trained, tmp_path, monkeypatch, capsys):
    run, data = trained
    out = tmp_path / "fit.json"
    monkeypatch.setattr(sys, "argv", ["phase_fit.py", str(run), "--data", str(data), "--per-task", "32",
                                      "--tasks", "synthetic", "--out", str(out)])
    assert phase_fit.main() == 0
    assert json.loads(out.read_text()) == json.loads(capsys.readouterr().out)
    for argv, says in (([str(run), "--data", str(data), "--tasks", "nope"], "no sample of nope"),
                       ([str(run), "--data", str(data), "--per-task", "1"], "at least 2 samples"),
                       ([str(run), "--data", str(data), "--bins", "4,x"], "comma-separated whole numbers"),
                       ([str(data), "--data", str(data)], "not a training run"),
                       ([str(run), "--data", str(run)], "not a dataset folder")):
        monkeypatch.setattr(sys, "argv", ["phase_fit.py", *argv])
        with pytest.raises(SystemExit):
            phase_fit.main()
        assert says in capsys.readouterr().err


def test_a_chunk_with_its_gripper_command_flipped_is_scored_wrong_there_alone(trained, monkeypatch):
    from pipelines.policy import Policy

    run, data = trained
    policy = Policy.load(run)

    class Flipped:   # the recorded chunk with the gripper's open and closed swapped, whatever the frames
        def sample(self, batch, steps, generator):
            a = batch["action"].clone()
            a[..., 3] = -a[..., 3]
            return {"action": a}

    policy.model = Flipped()
    monkeypatch.setattr(Policy, "load", classmethod(lambda cls, *a, **k: policy))
    whole = phase_fit.measure(run, data, per_task=32)["fit"]["all"]["all"]
    assert whole["sign_wrong"] == [1.0]
    assert whole["per_dim"][:3] == [0.0, 0.0, 0.0] and whole["per_dim"][3] > 0
    # the error pooled over the four dims (as many values each) is the gripper's over 4; no frames are read
    assert whole["own_frames"] == pytest.approx(whole["per_dim"][3] / 4, rel=1e-3)
    assert whole["ratio"] == pytest.approx(1.0)
