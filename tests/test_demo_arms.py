"""bench/demo_arms.py: each arm is the demo's config with one change, written as TOML the trainer reads back."""
from __future__ import annotations

import dataclasses
import json
import sys
import tomllib
from pathlib import Path

import pytest

from dustdata.convert import run, synthetic
from dustdata.shards.writer import DatasetWriter
from pipelines.config import load

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import demo_arms  # noqa: E402


TASKS = ("close_drawer", "pick_place_bowl", "pick_place_bowl", "press_button", "stack_cube")


def _named(source: str):
    """A synthetic episode under a DustBench log's name (what a recorded robot episode's source is)."""
    task, index = source.rsplit("/", 1)[1].removesuffix(".mcap").rsplit("_", 1)
    ep = next(synthetic.reader("dustbench_cartesian", frames=6, size=(16, 16))(f"synthetic:0:{int(index)}"))
    return iter([dataclasses.replace(ep, uid=f"{task}_{index}_4b0c9710d8", source=source)])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """The demo's data folder with a robot dataset of one episode per shard, written by the real writer."""
    root = tmp_path_factory.mktemp("data")
    with DatasetWriter(root / "robot", settings={"converter": "synthetic"}, max_shard_samples=6) as w:
        run([f"/logs/{t}_{i:05d}.mcap" for i, t in enumerate(TASKS)], _named, w)
    return root


def shares(raw: dict) -> dict[str, float]:
    total = sum(e["weight"] for e in raw["data"])
    out: dict[str, float] = {}
    for e in raw["data"]:
        kind = ("starts" if "starts" in e else "free" if e.get("actions") is False else "acting")
        out[kind] = out.get(kind, 0.0) + e["weight"] / total
    return out


@pytest.mark.parametrize("arm", list(demo_arms.ARMS))
def test_every_arm_is_a_config_the_trainer_reads_back_unchanged(arm, recorded, tmp_path):
    raw = demo_arms.arm_config(arm, recorded, tmp_path / arm, seed=3)
    text = demo_arms.toml_dump(raw)
    assert tomllib.loads(text) == raw
    cfg = load(base=tomllib.loads(text))
    assert cfg.seed == 3 and cfg.out == str(tmp_path / arm)
    assert all(Path(e["path"]).parent == recorded for e in cfg.data)


def test_the_arms_change_what_they_say(recorded, tmp_path):
    arm = lambda name: demo_arms.arm_config(name, recorded, tmp_path / "r", 0)  # noqa: E731
    demo, human = arm("demo"), arm("human")
    assert {e["path"] for e in demo["data"]} == {str(recorded / "robot")} and shares(demo)["starts"] == 0.5
    # the demo's mixture until note 75: robot 3, the hand 1 (action-free), starts 4
    assert [(Path(e["path"]).name, e["weight"], e.get("actions", True), e.get("starts")) for e in human["data"]] == \
        [("robot", 3.0, True, None), ("human", 1.0, False, None), ("robot", 4.0, True, 4)]
    video = arm("human_video")
    assert video["data"][:-1] == human["data"]
    assert video["data"][-1] == {"path": str(recorded / "video"), "weight": 1.0, "actions": False}
    b36 = arm("human_b36")
    # 32 of 36 rows carry actions on average, as 32 of 32 do without the hand
    assert b36["batch_size"] * (1 - shares(b36)["free"]) == pytest.approx(32)
    both = arm("human_video_b40")
    assert both["batch_size"] == 40 and both["batch_size"] * (1 - shares(both)["free"]) == pytest.approx(32)
    added = arm("human_added")
    # the shipped config's action rows (16 later steps and 16 first steps a batch) plus 4 of the hand's
    rows = {k: v * added["batch_size"] for k, v in shares(added).items()}
    assert rows == pytest.approx({"acting": 16, "starts": 16, "free": 4})
    free = arm("robot_free")
    assert {e["path"] for e in free["data"]} == {str(recorded / "robot")}
    assert [(e["weight"], e.get("actions")) for e in free["data"]] == [(e["weight"], e.get("actions"))
                                                                       for e in human["data"]]
    assert arm("human_detached")["arch"]["free_cond_grad"] is False and "free_cond_grad" not in human["arch"]
    events = arm("events")
    assert events["cond_aux_events"] is True and not demo.get("cond_aux_events")
    assert {k: v for k, v in events.items() if k != "cond_aux_events"} == demo
    assert arm("learned")["frames"] == "learned" and demo["frames"] == "patches"
    assert {**arm("learned"), "frames": "patches"} == demo
    assert {**arm("lr6e-4"), "lr": demo["lr"]} == demo and arm("lr6e-4")["lr"] == 2 * demo["lr"]
    assert demo["steps"] == 4500 and arm("steps4500") == demo   # the shipped config since note 76
    assert {**arm("steps3000"), "steps": 4500} == demo and arm("steps3000")["steps"] == 3000
    assert {**arm("steps9000"), "steps": 4500} == demo and arm("steps9000")["steps"] == 9000
    assert {**arm("steps13500"), "steps": 4500} == demo and arm("steps13500")["steps"] == 13500
    assert {**arm("steps18000"), "steps": 4500} == demo and arm("steps18000")["steps"] == 18000
    assert arm("shift0")["frame_shift"] == 0 and "frame_shift" not in demo   # the config's default 4 otherwise
    assert {k: v for k, v in arm("shift0").items() if k != "frame_shift"} == demo
    assert {**arm("pool12"), "patch_pool": 6} == demo and arm("pool12")["patch_pool"] == 12
    assert arm("shift0_pool12") == {**arm("shift0"), "patch_pool": 12}
    assert arm("steps13500_shift0") == {**arm("steps13500"), "frame_shift": 0}
    assert arm("steps13500_pool12") == {**arm("steps13500"), "patch_pool": 12}
    assert arm("steps13500_meanstd") == {**arm("steps13500"), "action_norm": "mean_std"}
    assert arm("steps13500_pool24") == {**arm("steps13500"), "patch_pool": 24}
    assert arm("steps13500_grid8") == {**arm("steps13500"), "patch_grid": 8}
    # the pick tasks' shards (1, 2 and 4: one episode each) beside the whole robot data, the starts half kept
    picks = arm("picks")
    assert [(e["weight"], e.get("subset"), e.get("starts")) for e in picks["data"]] == \
        [(1.5, None, None), (1.5, [1, 2, 4], None), (3.0, None, 4)]
    assert {e["path"] for e in picks["data"]} == {str(recorded / "robot")} and shares(picks)["starts"] == 0.5
    assert {**picks, "data": demo["data"]} == demo
    # the starts entry drawing the steps after every gripper change too, at the same weight
    dec = arm("decisions")
    assert [(e["weight"], e.get("starts"), e.get("decisions")) for e in dec["data"]] == [(3.0, None, None),
                                                                                        (3.0, None, 4)]
    assert {**dec, "data": demo["data"]} == demo


def test_the_summary_pools_seeds_with_a_wilson_interval(tmp_path):
    for seed, wins in ((0, [3, 0]), (1, [1, 2])):
        run = tmp_path / f"robot_s{seed}"
        run.mkdir()
        (run / "metrics.jsonl").write_text("".join(json.dumps({"step": 50 * i, "loss_action": 0.1 * i,
                                                              "step_time": 0.3}) + "\n" for i in range(1, 6)))
        ev = tmp_path / f"robot_s{seed}.eval"
        ev.mkdir()
        tasks = {t: {"successes": w, "episodes": 10} for t, w in zip(("open_drawer", "press_button"), wins)}
        (ev / "results.json").write_text(json.dumps({"settings": [{"tasks": tasks}]}))
    res = demo_arms.summarize(tmp_path, ["robot", "demo"], [0, 1])
    assert list(res["arms"]) == ["robot"]            # an arm with no evaluated seed is left out
    pooled = res["arms"]["robot"]["pooled"]
    assert (pooled["successes"], pooled["episodes"], pooled["rate"]) == (6, 40, 0.15)
    assert pooled["ci95"][0] < 0.15 < pooled["ci95"][1]
    assert res["arms"]["robot"]["seeds"][0]["action_loss_last20"] == 0.5
    assert "| robot | 0 | 3/20 |" in demo_arms.markdown(res, "cpu")


def test_a_run_with_an_ema_is_paired_with_its_raw_weights_episode_by_episode(tmp_path):
    run = tmp_path / "steps13500_ema_s0"
    run.mkdir()
    (run / "metrics.jsonl").write_text(json.dumps({"step": 50, "loss_action": 0.1, "step_time": 0.3}) + "\n")

    def results(wins: list[bool]) -> dict:   # 8 press_button episodes, the same seeds in both evaluations
        episodes = [{"task": "press_button", "seed": 100 + i, "success": w} for i, w in enumerate(wins)]
        return {"settings": [{"tasks": {"press_button": {"successes": sum(wins), "episodes": len(wins)}},
                              "episodes": episodes}]}
    ema = [True, True, True, True, True, True, False, False]
    raw = [True, False, False, False, False, False, False, True]
    for name, wins in ((".eval", ema), (".eval_raw", raw)):
        (tmp_path / f"{run.name}{name}").mkdir()
        (tmp_path / f"{run.name}{name}" / "results.json").write_text(json.dumps(results(wins)))
    s = demo_arms.summarize(tmp_path, ["steps13500_ema"], [0])["arms"]["steps13500_ema"]["seeds"][0]
    assert (s["successes"], s["raw"]["successes"], s["raw"]["tasks"]) == (6, 2, {"press_button": 2})
    # 5 episodes succeed with the EMA only, 1 raw only: two-sided sign test 2 * (C(6,0) + C(6,1)) / 2^6
    assert s["raw"]["ema_vs_raw"] == {"episodes": 8, "only_a": 5, "only_b": 1, "sign_test_p": round(14 / 64, 4)}
    md = demo_arms.markdown({"arms": {"steps13500_ema": {"change": "x", "seeds": {0: s},
                                                         "pooled": {"successes": 6, "episodes": 8, "rate": 0.75,
                                                                    "ci95": [0.4, 0.9]}}}}, "cpu")
    assert "| steps13500_ema | 0 | 6/8 | 2/8 | press_button 2 | 5 | 1 | 0.2188 |" in md


def test_a_run_is_evaluated_with_its_raw_weights_too_only_when_it_keeps_an_ema(tmp_path, recorded):
    for arm in ("steps13500", "steps13500_ema"):
        (tmp_path / f"{arm}_s0.toml").write_text(demo_arms.toml_dump(
            demo_arms.arm_config(arm, recorded, tmp_path / f"{arm}_s0", seed=0)))
    assert demo_arms.evaluations(tmp_path / "steps13500_s0") == [(tmp_path / "steps13500_s0.eval", "auto")]
    assert demo_arms.evaluations(tmp_path / "steps13500_ema_s0") == [(tmp_path / "steps13500_ema_s0.eval", "auto"),
                                                                     (tmp_path / "steps13500_ema_s0.eval_raw", "raw")]
