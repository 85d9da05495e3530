"""`dustdata eval`: closed-loop DustBench rollouts, success measured with intervals, reproducible from the seeds."""
import json
import math

import cv2
import numpy as np
import pytest

from pipelines.evaluate import EvalError, default_out, evaluate, main, markdown, resolve, wilson
from dustdata.sim.dustbench import TASKS

CART, ARM = "dustbench_cartesian", "dustbench_arm"
TWO = ["press_button", "open_drawer"]


class ZeroPolicy:
    """Garbage: a chunk of zeros (the TCP sent to the robot's base), whatever it sees."""
    embodiments = [CART]
    cameras = ["side", "wrist"]
    chunk = 4
    last_nfe = 4

    def __init__(self):
        self.seen, self.resets = [], []

    def reset(self, seed: int) -> None:
        self.resets.append(seed)

    def act(self, images, state, instruction, *, embodiment, steps=4, q=1, mode="joint"):
        self.seen.append(({c: (im.shape, im.dtype) for c, im in images.items()}, state.shape, embodiment, steps, q))
        return np.zeros((self.chunk, 4), np.float32)


class BaselinePolicy(ZeroPolicy):
    """Like groot_dit / flare: refuses q > 1."""

    def act(self, images, state, instruction, *, embodiment, steps=4, q=1, mode="joint"):
        if q != 1:
            raise ValueError(f"groot_dit samples no vision stream: q must be 1, got {q}")
        return super().act(images, state, instruction, embodiment=embodiment, steps=steps, q=q, mode=mode)


def outcomes(report: dict) -> list[list[dict]]:
    """Per setting, the per-episode records without the wall-clock latency."""
    return [[{k: v for k, v in r.items() if k != "latency_ms"} for r in row["episodes"]] for row in report["settings"]]


@pytest.fixture(scope="module")
def expert_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    report = evaluate("expert", tasks=TWO, episodes=2, seeds=[0, 1], qs=[1, 4], zero_vision=True, out=out, video=1)
    return out, report


def test_wilson_interval_matches_known_values():
    assert wilson(0, 10) == pytest.approx((0.0, 0.27754), abs=1e-5)
    assert wilson(10, 10) == pytest.approx((0.72246, 1.0), abs=1e-5)
    assert wilson(5, 10) == pytest.approx((0.23659, 0.76341), abs=1e-5)
    assert wilson(0, 0) == (0.0, 1.0)
    assert wilson(10, 10)[1] == 1.0 and wilson(0, 10)[0] == 0.0


def test_expert_is_deterministic_across_runs_and_workers(expert_run, tmp_path):
    _, first = expert_run
    again = evaluate("expert", tasks=TWO, episodes=2, seeds=[0, 1], qs=[1, 4], zero_vision=True, out=tmp_path / "a")
    pooled = evaluate("expert", tasks=TWO, episodes=2, seeds=[0, 1], qs=[1, 4], zero_vision=True, workers=2,
                      out=tmp_path / "b")
    assert outcomes(first) == outcomes(again) == outcomes(pooled)
    seeds = [(r["task"], r["seed_set"], r["episode"], r["seed"]) for r in first["settings"][0]["episodes"]]
    assert len(seeds) == 8 and len({s for *_, s in seeds}) == 8          # every task and seed set: its own layout
    # every setting runs the same episodes (a paired comparison)
    assert [[r["seed"] for r in row["episodes"]] for row in first["settings"]] == [[s for *_, s in seeds]] * 3


def test_the_expert_succeeds_on_both_embodiments(expert_run, tmp_path):
    _, report = expert_run
    for row in report["settings"]:
        assert all(row["tasks"][t]["rate"] >= 0.9 for t in TWO)
    arm = evaluate("expert", tasks=["close_drawer"], embodiment=ARM, episodes=3, out=tmp_path)
    assert arm["config"]["embodiment"] == ARM and arm["settings"][0]["overall"]["rate"] >= 0.9


def test_outputs_agree_with_the_episode_records(expert_run):
    out, report = expert_run
    assert json.loads((out / "results.json").read_text()) == report
    assert [row["name"] for row in report["settings"]] == ["q=1", "q=4", "zero-vision"]
    assert report["policy"] == {"spec": "expert", "noise": 0.003}
    assert (report["config"]["chunk"], report["config"]["exec_horizon"]) == (1, 1)
    for row in report["settings"]:
        records = row["episodes"]
        for task in TWO:
            mine = [r for r in records if r["task"] == task]
            s = sum(r["success"] for r in mine)
            assert (row["tasks"][task]["successes"], row["tasks"][task]["episodes"]) == (s, 4)
            assert row["tasks"][task]["ci95"] == pytest.approx(wilson(s, 4))
            assert row["tasks"][task]["mean_steps"] == pytest.approx(np.mean([r["steps"] for r in mine]))
        assert row["categories"]["other"]["successes"] == row["tasks"]["press_button"]["successes"]
        assert row["categories"]["open_close"]["successes"] == row["tasks"]["open_drawer"]["successes"]
        assert row["overall"]["successes"] == sum(r["success"] for r in records)
        assert row["overall"]["episodes"] == 8
        assert row["act_calls"] == sum(r["act_calls"] for r in records) == sum(r["steps"] for r in records)
        assert 0 <= row["latency_ms"]["p50"] <= row["latency_ms"]["p95"]
    table = (out / "results.md").read_text()
    assert table == markdown(report)
    q1 = report["settings"][0]
    cell = lambda e: f"{100 * e['rate']:.1f} [{100 * e['ci95'][0]:.1f}, {100 * e['ci95'][1]:.1f}]"
    assert f"| q=1 | {cell(q1['tasks']['press_button'])} | {cell(q1['tasks']['open_drawer'])} |" in table
    assert "| setting | press_button | open_drawer | open_close | other | average | ms/call |" in table
    png = cv2.imread(str(out / "results.png"))
    assert png is not None and png.ndim == 3 and png.shape[0] > 100
    videos = sorted((out / "videos").glob("*.mp4"))
    first = q1["episodes"][0]
    assert [v.name for v in videos] == [f"joint-q1_{first['task']}_{first['seed']}.mp4"]
    cap = cv2.VideoCapture(str(videos[0]))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == first["steps"] + 1   # the reset frame, then one per step
    ok, frame = cap.read()
    assert ok and frame.shape == (96, 96, 3)


def test_chunks_run_open_loop_for_the_exec_horizon_and_garbage_fails(tmp_path):
    policy = ZeroPolicy()
    report = evaluate(policy, tasks=TWO, episodes=2, exec_horizon=3, out=tmp_path)
    row = report["settings"][0]
    for r in row["episodes"]:
        assert r["steps"] == {"press_button": 40, "open_drawer": 45}[r["task"]]    # never succeeds: the horizon
        assert r["act_calls"] == math.ceil(r["steps"] / 3)
        assert r["nfe"] == 4 * r["act_calls"]
    assert row["overall"]["successes"] == 0 and row["overall"]["ci95"][1] < 0.5
    assert row["mean_nfe"] == 4.0
    assert policy.resets[1:] == [r["seed"] for r in row["episodes"]]   # after the first call's probe: one per episode
    images, state_shape, embodiment, steps, q = policy.seen[-1]
    assert images == {"side": ((96, 96, 3), np.uint8), "wrist": ((96, 96, 3), np.uint8)}
    assert (state_shape, embodiment, steps, q) == ((4,), CART, 4, 1)
    default = evaluate(ZeroPolicy(), tasks=["press_button"], episodes=1, out=tmp_path / "d")
    assert default["config"]["exec_horizon"] == 2 and default["settings"][0]["episodes"][0]["act_calls"] == 20


def test_a_setting_the_policy_refuses_is_recorded_as_skipped(tmp_path):
    report = evaluate(BaselinePolicy(), tasks=["press_button"], episodes=1, qs=[1, 4], zero_vision=True,
                      out=tmp_path)
    q1, q4, zv = report["settings"]
    assert q4["skipped"] == "groot_dit samples no vision stream: q must be 1, got 4" and "episodes" not in q4
    assert q1["skipped"] is None and q1["overall"]["episodes"] == 1 and zv["overall"]["episodes"] == 1
    assert "| q=4 | skipped: groot_dit samples no vision stream" in (tmp_path / "results.md").read_text()
    with pytest.raises(EvalError, match="the policy refuses every setting: groot_dit samples no vision stream"):
        evaluate(BaselinePolicy(), tasks=["press_button"], episodes=1, qs=[2, 4], out=tmp_path / "none")


@pytest.mark.parametrize("argv, message", [
    (["expert", "--tasks", "press_button,fly"], "unknown task(s) fly; DustBench has pick_place_bowl"),
    (["expert", "--embodiment", "franka_fr3_joint"], "unknown embodiment 'franka_fr3_joint'; DustBench has"),
    (["expert", "--exec-horizon", "4"], "exec horizon 4 must be in 1..1 (the policy's chunk length)"),
    (["expert", "--episodes", "0"], "episodes must be >= 1, got 0"),
    (["{tmp}/nowhere"], "nowhere: no such run or checkpoint folder"),
    (["{tmp}"], "no checkpoint (ckpt-XXXXXXX/ with meta.json) in this folder"),
])
def test_refusals_are_one_line_and_exit_2(argv, message, tmp_path, capsys):
    argv = [a.format(tmp=tmp_path) for a in argv] + ["--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("dustdata eval: error: ") and message in err and err.count("\n") == 1
    assert not (tmp_path / "out" / "results.json").exists()


def test_an_embodiment_the_policy_cannot_act_for_is_refused(tmp_path):
    with pytest.raises(EvalError, match="the policy cannot act for dustbench_arm; it acts for dustbench_cartesian"):
        evaluate(ZeroPolicy(), tasks=list(TASKS), embodiment=ARM, out=tmp_path)


def test_a_run_resolves_once_to_its_latest_checkpoint(tmp_path):
    import torch

    from pipelines import checkpoint

    run = tmp_path / "run"
    for step in (200, 400):
        checkpoint.save(run, step, torch.nn.Linear(2, 2), {"model": "dust", "stage": "finetune"}, {})
    spec, ident = resolve(run)
    assert spec == str(run / "ckpt-0000400")      # what the workers load, even if the run saves ckpt-0000600
    assert ident == {"spec": str(run), "checkpoint": str((run / "ckpt-0000400").resolve()), "step": 400,
                     "model": "dust", "stage": "finetune"}
    assert resolve(run / "ckpt-0000200")[1]["step"] == 200
    assert default_out(run) == run / "eval"
    assert default_out(run / "ckpt-0000200") == run / "eval" / "ckpt-0000200"   # not inside a pruned folder
    assert default_out("expert").name == "eval-expert"


class RampPolicy(ZeroPolicy):
    """Each call returns the chunk [call, call, ...] + 10 * position, so an executed action names its plans."""
    chunk = 3

    def act(self, images, state, instruction, *, embodiment, steps=4, q=1, mode="joint"):
        call = len(self.seen)
        super().act(images, state, instruction, embodiment=embodiment, steps=steps, q=q, mode=mode)
        return np.stack([np.full(4, call + 10.0 * i, np.float32) for i in range(self.chunk)])


def test_temporal_ensembling_averages_every_plan_covering_the_step(tmp_path, monkeypatch):
    from pipelines import evaluate as ev

    executed = []
    real_env = ev.Rollouts.env

    def spy_env(self, task):
        env = real_env(self, task)
        if not getattr(env, "_spied", False):
            step = env.step
            env.step = lambda action, render=False: (executed.append(np.array(action)), step(action, render=render))[1]
            env._spied = True
        return env

    monkeypatch.setattr(ev.Rollouts, "env", spy_env)
    report = evaluate(RampPolicy(), tasks=["press_button"], episodes=1, ensemble=0.5, out=tmp_path)
    assert report["config"]["exec_horizon"] == 1 and report["config"]["ensemble"] == 0.5
    assert "chunks ensembled (M = 0.5)" in (tmp_path / "results.md").read_text()
    rec = report["settings"][0]["episodes"][0]
    assert rec["act_calls"] == rec["steps"] == len(executed) == 40
    # the probe call is call 0, so the episode's plan j (made at step j) is call j + 1: [j+1, j+11, j+21]
    w = np.exp(-0.5 * np.arange(3))
    assert executed[0][0] == pytest.approx(1.0)
    assert executed[1][0] == pytest.approx((w[0] * 11 + w[1] * 2) / w[:2].sum())
    for t in range(2, 40):   # plans t-2, t-1, t cover step t, oldest first
        want = (w[0] * (t - 1 + 20) + w[1] * (t + 10) + w[2] * (t + 1)) / w.sum()
        assert executed[t] == pytest.approx(np.full(4, want))
    with pytest.raises(EvalError, match="ensemble weight M must be a finite number >= 0, got -1"):
        evaluate(RampPolicy(), tasks=["press_button"], episodes=1, ensemble=-1.0, out=tmp_path / "bad")


class NoisyPolicy(ZeroPolicy):
    """Its chunk is drawn from a generator that reset(seed) re-seeds, as a diffusion policy's initial noise."""

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self.rng = np.random.default_rng(seed)

    def act(self, images, state, instruction, *, embodiment, steps=4, q=1, mode="joint"):
        super().act(images, state, instruction, embodiment=embodiment, steps=steps, q=q, mode=mode)
        self.chunks = getattr(self, "chunks", []) + [self.rng.normal(size=(self.chunk, 4)).astype(np.float32)]
        return self.chunks[-1]


@pytest.mark.parametrize("noise", ["fresh", "episode"])
def test_episode_noise_starts_every_plan_from_the_same_noise(noise, tmp_path):
    policy = NoisyPolicy()
    report = evaluate(policy, tasks=["press_button"], episodes=1, noise=noise, out=tmp_path)
    assert report["config"]["noise"] == noise
    rec = report["settings"][0]["episodes"][0]
    plans = policy.chunks[1:]   # after the first call's probe
    assert len(plans) == rec["act_calls"] == 20
    same = [np.array_equal(plans[0], c) for c in plans[1:]]
    assert all(same) if noise == "episode" else not any(same)
    assert ("one noise per episode" in (tmp_path / "results.md").read_text()) == (noise == "episode")


def test_seeds_counts_sets_or_lists_them_and_refuses_a_count_of_zero(capsys):
    from pipelines.evaluate import build_parser

    parse = lambda *a: build_parser().parse_args(["expert", *a]).seeds  # noqa: E731
    assert parse() == [0]
    assert parse("--seeds", "1") == [0]
    assert parse("--seeds", "3") == [0, 1, 2]
    assert parse("--seeds", "1,") == [1]
    assert parse("--seeds", "3,4") == [3, 4]
    for bad in ("0", "-1", "x", "2,-1"):
        with pytest.raises(SystemExit):
            parse("--seeds", bad)
        err = capsys.readouterr().err
        assert "--seeds" in err and ("seed sets" in err or "integers" in err)
