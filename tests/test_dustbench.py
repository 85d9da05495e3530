"""DustBench: the environment contract, the scripted experts, and recordings through dustdata's converters."""
import csv
import json

import numpy as np
import pytest

from dustdata.cli import main
from dustdata.convert.mcap import McapLog
from dustdata.embodiment import Embodiment
from dustdata.shards.manifest import load_manifest
from dustdata.shards.reader import Dataset
from dustdata.sim.dustbench import CAMERAS, CATEGORIES, EMBODIMENTS, TASKS, cli, experts, make_env, make_expert, record
from dustdata.sim.dustbench.tasks import put_free, set_joint_q

CART, ARM = "dustbench_cartesian", "dustbench_arm"
CONFIGS = cli.CONFIGS


def run_expert(env, seed: int, noise: float = record.NOISE) -> bool:
    obs = env.reset(seed=seed, render=False)
    expert = make_expert(env, noise, seed)
    done, info = False, {}
    while not done:
        obs, done, info = env.step(expert.act(obs), render=False)
    return info["success"]


def samples_of(out):
    return sorted(Dataset(out), key=lambda s: (s["meta"]["episode"], s["meta"]["t"]))


def replay_images(task: str, embodiment: str, seed: int, actions: np.ndarray, camera: str) -> list[np.ndarray]:
    """What `camera` saw at every control step of a recorded demo, re-run from its actions."""
    env = make_env(task, embodiment, seed)
    images = [env.reset()["images"][camera]]
    for a in actions[:-1]:
        images.append(env.step(a)[0]["images"][camera])
    return images


# ------------------------------------------------------------------------------------ the contract

def test_tasks_cover_the_three_categories_and_both_embodiments_are_registered():
    assert CATEGORIES == ("pick_place", "open_close", "other")
    assert len(TASKS) >= 6 and set(TASKS.values()) == set(CATEGORIES)
    for name, (sid, d_s, d_a) in {CART: (5, 4, 4), ARM: (6, 6, 6)}.items():
        emb = Embodiment.resolve(name)
        assert (emb.id, emb.state_dim, emb.action_dim, emb.cameras, emb.rate_hz, emb.k) == \
               (sid, d_s, d_a, ["side", "wrist"], 10.0, 8)
        assert emb.norm_modes("action")[-1] == "binary"
    assert set(EMBODIMENTS) == {CART, ARM}


@pytest.mark.parametrize("embodiment", [CART, ARM])
def test_observation_and_action_shapes_follow_the_embodiment(embodiment):
    emb = Embodiment.resolve(embodiment)
    for task, category in TASKS.items():
        env = make_env(task, embodiment, seed=1, image_size=48)
        obs = env.reset()
        assert (env.task, env.category) == (task, category) and env.horizon > 0
        assert set(obs["images"]) == set(CAMERAS)
        for img in obs["images"].values():
            assert img.shape == (48, 48, 3) and img.dtype == np.uint8 and img.std() > 5
        assert obs["state"].dtype == np.float32 and obs["state"].shape == (emb.state_dim,)
        obs, done, info = env.step(make_expert(env, 0.0, 1).act(obs))
        assert obs["state"].shape == (emb.state_dim,) and not done and info == {"success": False, "t": 1}
        assert isinstance(obs["instruction"], str) and obs["instruction"] == env.instruction
        env.close()


def test_instructions_come_from_templates_and_differ_with_the_colours():
    env = make_env("pick_place_bowl", CART, seed=0)
    seen = set()
    for seed in range(12):
        env.reset(seed=seed, render=False)
        lay = env.layout
        assert env.instruction == (f"pick the {lay['cube_colours'][lay['target']]} cube and place it in the "
                                   f"{lay['bowl_colours'][lay['bowl']]} bowl")
        seen.add(env.instruction)
    assert len(seen) >= 6
    drawer = make_env("open_drawer", ARM, seed=3)
    drawer.reset(render=False)
    assert drawer.instruction == f"open the {drawer.layout['colours'][drawer.layout['target']]} drawer"


def test_reset_and_step_are_deterministic_and_rendering_leaves_physics_alone():
    a, b = make_env("stack_cube", ARM, seed=5), make_env("stack_cube", ARM, seed=6)
    obs_a, obs_b = a.reset(), b.reset(seed=5)           # re-seeding reaches the same start
    assert obs_a["instruction"] == obs_b["instruction"]
    np.testing.assert_array_equal(obs_a["state"], obs_b["state"])
    np.testing.assert_array_equal(obs_a["images"]["side"], obs_b["images"]["side"])
    expert = make_expert(a, 0.003, 5)
    for t in range(15):
        action = expert.act(obs_a)
        obs_a, _, _ = a.step(action)
        obs_b, _, _ = b.step(action, render=t % 2 == 0)
        np.testing.assert_array_equal(obs_a["state"], obs_b["state"])
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
    np.testing.assert_array_equal(obs_a["images"]["wrist"], b.observe()["images"]["wrist"])
    other = make_env("stack_cube", ARM, seed=7)
    other.reset(render=False)
    assert other.layout["cubes"] != a.layout["cubes"]


def test_the_same_seed_lays_out_the_same_scene_for_both_embodiments():
    cart, arm = make_env("push_zone", CART, 11), make_env("push_zone", ARM, 11)
    cart.reset(render=False), arm.reset(render=False)
    assert cart.layout == arm.layout and cart.instruction == arm.instruction


def test_bad_arguments_are_refused_with_what_is_known():
    with pytest.raises(ValueError, match="unknown DustBench task 'fold'.*pick_place_bowl"):
        make_env("fold", CART, 0)
    with pytest.raises(ValueError, match="unknown DustBench embodiment 'ur5'.*dustbench_arm"):
        make_env("open_drawer", "ur5", 0)
    env = make_env("open_drawer", ARM, 0)
    env.reset(render=False)
    with pytest.raises(ValueError, match=r"dustbench_arm: action must have shape \(6,\), got \(4,\)"):
        env.step(np.zeros(4))
    with pytest.raises(ValueError, match="dustbench_arm: action has a non-finite value"):
        env.step(np.full(6, np.nan))


def test_success_reads_the_scene():
    env = make_env("pick_place_bowl", CART, seed=2)
    env.reset(render=False)
    lay = env.layout
    target, wrong = lay["bowls"][lay["bowl"]], lay["bowls"][1 - lay["bowl"]]
    put_free(env, f"cube{lay['target']}", (*target, 0.024))
    assert env.success()
    put_free(env, f"cube{lay['target']}", (*wrong, 0.024))
    assert not env.success()
    put_free(env, f"cube{(lay['target'] + 1) % 3}", (*target, 0.024))   # another cube in the right bowl
    assert not env.success()

    drawer = make_env("open_drawer", CART, seed=2)
    drawer.reset(render=False)
    i = drawer.layout["target"]
    set_joint_q(drawer, f"drawer{1 - i}", 0.14)
    assert not drawer.success()
    set_joint_q(drawer, f"drawer{i}", 0.12)
    assert drawer.success()


def test_pressing_the_wrong_button_fails_the_task():
    env = make_env("press_button", CART, seed=4)
    obs = env.reset(render=False)
    lay = env.layout
    wrong = np.asarray(lay["buttons"][(lay["target"] + 1) % 3])
    for z in [0.1] * 8 + [0.03] * 6 + [0.1] * 4:
        obs, done, info = env.step(np.array([*wrong, z, 1.0]), render=False)
    assert env.flags["pressed"][(lay["target"] + 1) % 3] and not env.success()


# ------------------------------------------------------------------------------------- the experts

@pytest.mark.parametrize("task", list(TASKS))
def test_expert_succeeds_on_at_least_90_percent_of_seeds(task):
    cart = make_env(task, CART, seed=0)
    arm = make_env(task, ARM, seed=0)
    for env, seeds in ((cart, range(100, 120)), (arm, range(200, 210))):
        ok = [run_expert(env, seed) for seed in seeds]
        assert np.mean(ok) >= 0.9, f"{task} {env.embodiment}: failed seeds {[s for s, o in zip(seeds, ok) if not o]}"


def test_expert_is_reproducible_and_its_noise_changes_the_actions():
    def actions(noise, seed):
        env = make_env("close_drawer", CART, seed=8)
        obs = env.reset(render=False)
        expert = make_expert(env, noise, seed)
        return np.array([expert.act(obs) for _ in range(5)])
    np.testing.assert_array_equal(actions(0.003, 1), actions(0.003, 1))
    assert not np.array_equal(actions(0.003, 1), actions(0.003, 2))
    assert not np.array_equal(actions(0.0, 1), actions(0.01, 1))


def test_disturbances_push_the_robot_off_the_path_and_leave_the_experts_commands_as_they_were():
    env = make_env("pick_place_bowl", CART, seed=4)

    def run(disturb):
        obs = env.reset(render=False)
        expert = make_expert(env, record.NOISE, 4, disturb)
        acts, execs, done, info = [], [], False, {}
        while not done:
            acts.append(expert.act(obs))
            execs.append(expert.executed)
            obs, done, info = env.step(expert.executed, render=False)
        return np.array(acts), np.array(execs), info["success"]

    acts, execs, ok = run(0.0)
    assert ok and np.array_equal(acts, execs)   # no disturbance: the robot executes what the expert commands
    d_acts, d_execs, d_ok = run(0.02)
    assert d_ok   # the closed-loop expert recovers and completes the task
    off = np.linalg.norm(d_execs[:, :3] - d_acts[:, :3], axis=1)
    assert 0.002 < np.median(off[off > 0]) and off.max() > 0.02   # pushed by cm, now and then
    np.testing.assert_array_equal(d_execs[:, 3], d_acts[:, 3])   # the gripper command is never disturbed
    # the first steps (before any kick) are the undisturbed run's: the kicks have their own random stream
    first = int(np.argmax(off > 0))
    np.testing.assert_array_equal(d_acts[:first + 1], acts[:first + 1])
    with pytest.raises(ValueError, match="disturb must be >= 0"):
        make_expert(env, record.NOISE, 4, -0.01)


def test_calm_grip_keeps_new_kicks_off_the_grippers_changes_and_draws_the_same_kicks_elsewhere():
    env = make_env("stack_cube", CART, seed=1)

    def run(calm):
        obs = env.reset(render=False)
        expert = make_expert(env, record.NOISE, 1, 0.02, calm_grip=calm)
        offsets, gripping, done, info = [], [], False, {}
        while not done:
            expert.act(obs)
            offsets.append(expert.offset.copy())
            gripping.append(expert.gripping)
            obs, done, info = env.step(expert.executed, render=False)
        return np.array(offsets), np.array(gripping), info["success"]

    plain, plain_grip, _ = run(False)
    calm, grip, ok = run(True)
    assert ok and grip.sum() >= 5   # the grasp's 4 steps and the release's first (success ends the episode)
    kicked = lambda off: np.flatnonzero(np.linalg.norm(off[1:] - experts.DISTURB_DECAY * off[:-1], axis=1) > 1e-12) + 1
    assert kicked(calm).size and not grip[kicked(calm)].any()   # kicks, none while the gripper acts
    assert plain_grip[kicked(plain)].sum() == 2                 # where the plain run has two
    assert set(kicked(calm)) == set(kicked(plain)) - set(np.flatnonzero(plain_grip))   # the same steps otherwise
    first = int(np.argmax(grip))   # until the first grip the two runs are one: the stream draws the same kicks
    np.testing.assert_array_equal(calm[:first], plain[:first])


def test_a_disturbed_recording_logs_the_experts_commands_and_the_robots_states(tmp_path, capsys):
    demos = tmp_path / "demos"
    assert cli.main(["record", "--out", str(demos), "--kind", "mcap", "--tasks", "press_button", "--episodes", "1",
                     "--seed", "6", "--disturb", "0.02"]) == 0
    assert json.loads(capsys.readouterr().out)["written"] == 1
    mcap = demos / "press_button_00006.mcap"
    assert McapLog(mcap).metadata()["episode.disturb"] == "0.02"
    assert McapLog(mcap).metadata()["episode.calm_grip"] == "false"
    demo = record.rollout(make_env("press_button", CART, 6), record.NOISE, record.TAIL, lambda k, a: None, 0.02)
    plain = record.rollout(make_env("press_button", CART, 6), record.NOISE, record.TAIL, lambda k, a: None)
    assert not np.allclose(demo.states[:len(plain.states)][:, :3], plain.states[:len(demo.states)][:, :3], atol=1e-3)
    out = tmp_path / "ds"
    assert main(["convert", "mcap", str(demos), "--config", str(demos / "topic_map.yaml"), "-o", str(out)]) == 0
    samples = samples_of(out)
    np.testing.assert_allclose([s["state"] for s in samples], demo.states, atol=1e-6)
    np.testing.assert_allclose([s["action"][0] for s in samples], demo.actions, atol=1e-6)
    for argv, says in ((["--kind", "video", "--disturb", "0.02"], "only with --kind mcap"),
                       (["--kind", "mcap", "--disturb", "-1"], "--disturb must be >= 0"),
                       (["--kind", "mcap", "--calm-grip"], "--calm-grip only with --disturb")):
        with pytest.raises(SystemExit):
            cli.main(["record", "--out", str(tmp_path / "x"), *argv])
        assert says in capsys.readouterr().err


# ------------------------------------------------------------------------- recordings, converted

def test_recorded_mcaps_convert_and_give_back_what_the_env_saw(tmp_path, capsys):
    demos = tmp_path / "demos"
    assert cli.main(["record", "--out", str(demos), "--kind", "mcap", "--tasks", "stack_cube,open_drawer",
                     "--embodiment", ARM, "--episodes", "1", "--seed", "3", "--workers", "2"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary == {"kind": "mcap", "embodiment": ARM, "out": str(demos), "written": 2, "failed": []}
    assert (demos / "topic_map.yaml").read_text() == (CONFIGS / f"{ARM}.yaml").read_text()
    mcap = demos / "stack_cube_00003.mcap"
    demo = record.rollout(make_env("stack_cube", ARM, 3), record.NOISE, record.TAIL, lambda k, a: None)
    T = len(demo.actions)
    log = McapLog(mcap)
    counts = {t: info.count for t, info in log.topics().items()}
    assert counts == {record.SIDE: 3 * T, record.WRIST: 3 * T, record.JOINTS: 10 * T, record.GRIPPER: 10 * T,
                      record.COMMAND: T, record.GRIPPER_COMMAND: T}
    assert log.metadata()["episode.instruction"] == demo.instruction and demo.success

    out = tmp_path / "ds"
    assert main(["convert", "mcap", str(demos), "--config", str(demos / "topic_map.yaml"), "-o", str(out)]) == 0
    assert main(["validate", str(out)]) == 0
    manifest = load_manifest(out)
    assert manifest["fps"] == 10 and manifest["image_size"] == {"side": [96, 96], "wrist": [96, 96]}
    samples = [s for s in samples_of(out) if s["meta"]["episode"].startswith("stack_cube_00003")]
    assert len(samples) == T and {s["instruction"] for s in samples} == {demo.instruction}
    assert [s["meta"]["timestamp_ns"] for s in samples] == [record.START_NS + t * 10**8 for t in range(T)]
    np.testing.assert_allclose([s["state"] for s in samples], demo.states, atol=1e-6)
    np.testing.assert_allclose([s["action"][0] for s in samples], demo.actions, atol=1e-6)
    np.testing.assert_allclose(samples[0]["action"], demo.actions[:8], atol=1e-6)   # the chunk: the next k actions
    seen = replay_images("stack_cube", ARM, 3, demo.actions, "side")
    for t in (0, T // 2, T - 1):
        diff = np.abs(samples[t]["images"]["side"].astype(int) - seen[t].astype(int)).mean()
        assert diff < 3, f"frame {t} differs from the environment's by {diff:.1f} on average"


def test_cartesian_mcap_state_is_the_tcp_and_converts_with_its_config(tmp_path):
    mcap = tmp_path / "demo.mcap"
    demo = record.record_demo_mcap(mcap, "press_button", CART, seed=9)
    assert demo.success and not list(tmp_path.glob(".*"))   # no temporary left behind
    env = make_env("press_button", CART, 9)
    obs = env.reset(render=False)
    np.testing.assert_allclose(obs["state"][:3], env.robot.tcp(env.data), atol=1e-6)
    np.testing.assert_array_equal(obs["state"], demo.states[0])
    out = tmp_path / "ds"
    assert main(["convert", "mcap", str(mcap), "--config", str(CONFIGS / f"{CART}.yaml"), "-o", str(out)]) == 0
    assert main(["validate", str(out)]) == 0
    samples = samples_of(out)
    np.testing.assert_allclose([s["state"] for s in samples], demo.states, atol=1e-6)
    assert {float(s["action"][0][-1]) for s in samples} == {1.0}   # the button is pressed with a closed gripper
    assert samples[0]["meta"]["embodiment"] == CART


def test_recorded_video_converts_with_its_instructions(tmp_path, capsys):
    clips = tmp_path / "clips"
    assert cli.main(["record", "--out", str(clips), "--kind", "video", "--tasks", "close_drawer",
                     "--episodes", "2", "--seed", "4"]) == 0
    capsys.readouterr()
    with open(clips / "instructions.csv", newline="") as f:
        rows = {r["path"]: r["instruction"] for r in csv.DictReader(f)}
    assert sorted(rows) == ["close_drawer_00004.mp4", "close_drawer_00005.mp4"]
    demo = record.rollout(make_env("close_drawer", CART, 4), record.NOISE, record.TAIL, lambda k, a: None)
    assert rows["close_drawer_00004.mp4"] == demo.instruction
    out = tmp_path / "ds"
    assert main(["convert", "video", str(clips), "--instructions", str(clips / "instructions.csv"), "--fps", "10",
                 "--resize", "96x96", "-o", str(out)]) == 0
    assert main(["validate", str(out)]) == 0
    samples = [s for s in samples_of(out) if "close_drawer_00004" in s["meta"]["episode"]]
    assert len(samples) == len(demo.actions) and {s["instruction"] for s in samples} == {demo.instruction}
    assert samples[0]["meta"]["embodiment"] == "video_only" and "action" not in samples[0]
    seen = replay_images("close_drawer", CART, 4, demo.actions, "side")
    for t in (0, len(samples) - 1):   # 30 -> 10 fps keeps every third frame: the control steps'
        assert np.abs(samples[t]["images"]["image"].astype(int) - seen[t].astype(int)).mean() < 6


def test_recorded_hand_converts_as_egodex_and_retargets_to_the_known_hand(tmp_path, capsys):
    root = tmp_path / "egodex"
    assert cli.main(["record", "--out", str(root), "--kind", "egodex", "--tasks", "stack_cube",
                     "--episodes", "1", "--seed", "4"]) == 0
    capsys.readouterr()
    assert sorted(p.name for p in (root / "dustbench" / "stack_cube").iterdir()) == ["4.hdf5", "4.mp4"]
    out = tmp_path / "ds"
    assert main(["convert", "egodex", str(root), "--fps", "10", "--resize", "96x96", "-o", str(out)]) == 0
    assert main(["validate", str(out)]) == 0
    samples = samples_of(out)
    demo = record.rollout(make_env("stack_cube", CART, 4), record.NOISE, record.TAIL, lambda k, a: None)
    assert len(samples) == len(demo.actions) and samples[0]["instruction"] == demo.instruction
    assert samples[0]["meta"]["embodiment"] == "human_hands_fourier"
    # The drawn hand curls its fingers with the gripper: the retargeted right index is -(0.15 + closure),
    # but for the 4 Hz smoothing where the closure jumps.
    state = np.array([s["state"] for s in samples])
    closure = demo.states[:, -1]
    steady = np.abs(np.diff(closure, prepend=closure[0])) + np.abs(np.diff(closure, append=closure[-1])) < 0.01
    assert steady.sum() > len(closure) // 2 and closure.max() > 0.4
    np.testing.assert_allclose(state[steady, 26], -(0.15 + closure[steady]), atol=0.01)
    np.testing.assert_allclose(state[steady, 24], -0.9 - 0.6 * closure[steady], atol=0.01)   # thumb yaw


def test_failed_demos_are_not_kept(tmp_path, capsys, monkeypatch):
    from dustdata.sim.dustbench import tasks
    monkeypatch.setattr(tasks.PressButton, "horizon", 3)   # too short for the expert
    assert cli.main(["record", "--out", str(tmp_path), "--kind", "mcap", "--tasks", "press_button",
                     "--episodes", "1"]) == 0
    assert json.loads(capsys.readouterr().out)["failed"] == [{"task": "press_button", "seed": 0}]
    assert not list(tmp_path.glob("*.mcap")) and not list(tmp_path.glob(".*"))


def test_probe_suggests_the_measured_joint_states_not_the_commands(tmp_path, capsys):
    from dustdata.probe import probe_one, suggest_config

    assert cli.main(["record", "--out", str(tmp_path), "--kind", "mcap", "--tasks", "press_button",
                     "--episodes", "1"]) == 0
    found = probe_one(next(tmp_path.glob("*.mcap")), "mcap")
    assert {"/joint_states", "/command/joints"} <= set(found["topics"])
    assert suggest_config(found)["state"][0]["topic"] == "/joint_states"
