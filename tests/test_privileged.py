"""The privileged ceiling's path: DustBench scene tokens by replay, the loader's `privileged` condition,
a policy trained on it and evaluated closed-loop with the simulator's scene in place of the frames."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dustdata.cli import main
from dustdata.samples import decode_npy
from dustdata.shards.manifest import DatasetError, load_manifest
from dustdata.shards.rewrite import add_members, read_samples
from dustdata.sim.dustbench import cli, make_env
from dustdata.sim.dustbench.privileged import BINDING_DIM, BINDING_FEATURES, BINDING_TEXT_DIM, BINDING_TEXT_FEATURES, \
    BINDING_TEXT_TOKENS, BINDING_TOKENS, DIM, FEATURES, MAX_OBJECTS, TEXT_DIM, TEXT_TOKENS, PrivilegedError, \
    episode_source, observe, replay, scene_binding
from pipelines.config import ConfigError, load
from pipelines.data import LoaderError, MixtureSpec, make_loader
from pipelines.evaluate import evaluate
from pipelines.policy import Policy, PolicyError
from pipelines.train import Trainer

CART = "dustbench_cartesian"
COL = {f: i for i, f in enumerate(FEATURES)}


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("privileged")
    demos = root / "demos"
    assert cli.main(["record", "--out", str(demos), "--kind", "mcap", "--tasks", "press_button,open_drawer",
                     "--embodiment", CART, "--episodes", "1", "--seed", "4", "--workers", "1"]) == 0
    raw, emb, priv = root / "raw", root / "emb", root / "priv"
    assert main(["convert", "mcap", str(demos), "--config", str(demos / "topic_map.yaml"), "-o", str(raw)]) == 0
    assert main(["stats", str(raw)]) == 0
    assert main(["embed", str(raw), "-o", str(emb)]) == 0
    assert cli.main(["privileged", str(emb), "-o", str(priv)]) == 0
    return emb, priv


def samples(root):
    return [s for shard in load_manifest(root)["shards"] for s in read_samples(root / shard["path"])]


def test_every_sample_gets_the_scene_the_environment_had(datasets, capsys):
    emb, priv = datasets
    assert main(["validate", str(priv)]) == 0
    m = load_manifest(priv)
    assert m["privileged"] == {"source": "dustbench", "tokens": MAX_OBJECTS, "dim": DIM, "features": list(FEATURES)}
    old, new = samples(emb), samples(priv)
    assert [k for k, _ in old] == [k for k, _ in new]
    for (_, a), (_, b) in zip(old, new):
        assert {s: v for s, v in b.items() if s != "privileged.npy"} == a   # everything else is as it was
    first = {}
    for key, members in new:
        meta = json.loads(members["meta.json"])
        if meta["t"] == 0:
            first[meta["episode"].rsplit("_", 2)[0]] = decode_npy(members["privileged.npy"])
    env = make_env("press_button", CART, 4)
    env.reset(render=False)
    tok = first["press_button"]
    assert tok.dtype == np.float16 and tok.shape == (MAX_OBJECTS, DIM)
    assert tok[:3, COL["valid"]].tolist() == [1, 1, 1] and not tok[3:].any()      # 3 buttons, 2 padding tokens
    assert tok[:3, COL["task:press_button"]].all() and tok[:3, COL["kind:button"]].all()
    target = env.layout["target"]
    assert tok[target, COL["role:target"]] == 1 and tok[:3, COL["role:target"]].sum() == 1
    np.testing.assert_allclose(tok[target, [COL["x_dm"], COL["y_dm"]]],
                               (np.asarray(env.layout["buttons"][target]) - [0.45, 0.0]) * 10, atol=2e-3)
    np.testing.assert_allclose(tok.astype(np.float32), observe(env)[0], atol=2e-3)
    drawer = first["open_drawer"]
    assert drawer[:2, COL["kind:drawer"]].all() and drawer[:2, COL["role:target"]].sum() == 1


def test_the_binding_tokens_carry_colours_and_the_instructions_colours_not_roles(datasets, tmp_path):
    bcol = {f: i for i, f in enumerate(BINDING_FEATURES)}
    for task, seed in (("pick_place_bowl", 3), ("press_button", 4)):
        env = make_env(task, CART, seed)
        env.reset(render=False)
        tok, mask = observe(env, binding=True)
        roles, _ = observe(env)
        n = int(roles[:, COL["valid"]].sum())
        assert tok.shape == (BINDING_TOKENS, BINDING_DIM) and mask.tolist() == [True] * n + [False] * (5 - n) + [True]
        same = ["x_dm", "y_dm", "z_dm", "sin_yaw", "cos_yaw", "joint"]
        np.testing.assert_array_equal(tok[:n][:, [bcol[f] for f in same]], roles[:n][:, [COL[f] for f in same]])
        lay = env.layout
        colours = [*lay["cube_colours"], *lay["bowl_colours"]] if task == "pick_place_bowl" else lay["colours"]
        for j, colour in enumerate(colours):
            assert tok[j, bcol[f"colour:{colour}"]] == 1
            assert tok[j, [bcol[f] for f in bcol if f.startswith("colour:")]].sum() == 1
        named = tok[-1]
        words = list(env.layout["words"].values())
        assert named[bcol["instruction"]] == 1 and not tok[:-1, bcol["instruction"]].any()
        assert [f for f in bcol if f.startswith("named") and named[bcol[f]]] == [f"named{i}:{w}"
                                                                               for i, w in enumerate(words)]
        assert words[0] in env.instruction
    emb, _ = datasets   # the CLI writes them by replay, the manifest naming the layout
    assert cli.main(["privileged", str(emb), "-o", str(tmp_path / "bind"), "--binding"]) == 0
    m = load_manifest(tmp_path / "bind")["privileged"]
    assert (m["tokens"], m["dim"], m["binding"]) == (BINDING_TOKENS, BINDING_DIM, True)
    assert all(decode_npy(mm["privileged.npy"]).shape == (BINDING_TOKENS, BINDING_DIM)
               for _, mm in samples(tmp_path / "bind"))
    # a policy trained on them is fed the same layout by the evaluator; the instruction's token is what instruction
    # dropout and guidance mask
    Trainer(load(base={"out": str(tmp_path / "run"), "preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0,
                       "condition": "privileged", "data": [{"path": str(tmp_path / "bind")}],
                       "instruction_dropout": 0.5})).fit()
    policy = Policy.load(tmp_path / "run")
    assert policy.layout.scene == (BINDING_TOKENS, BINDING_DIM) and policy.guidable
    assert policy.instruction_channel == bcol["instruction"]
    report = evaluate(tmp_path / "run", tasks=["press_button"], embodiment=CART, episodes=1, out=tmp_path / "eval",
                      guidance=2.0)
    assert report["settings"][0]["overall"]["episodes"] == 1 and report["config"]["guidance"] == 2.0
    assert report["settings"][0]["mean_nfe"] == 8   # N_A = 4 steps, two evaluations each


def test_the_text_binding_tokens_carry_the_instructions_minilm_tokens(datasets, tmp_path):
    from dustdata.embed import load_text

    tcol = {f: i for i, f in enumerate(BINDING_TEXT_FEATURES)}
    bcol = {f: i for i, f in enumerate(BINDING_FEATURES)}
    env = make_env("open_drawer", CART, 4)
    env.reset(render=False)
    tok, mask = observe(env, binding="text")
    colours, _ = observe(env, binding=True)
    assert tok.shape == (BINDING_TEXT_TOKENS, BINDING_TEXT_DIM) and BINDING_TEXT_FEATURES[-1] == "valid"
    shared = [f for f in BINDING_TEXT_FEATURES if f in bcol]
    np.testing.assert_array_equal(tok[:MAX_OBJECTS, [tcol[f] for f in shared]],
                                  colours[:MAX_OBJECTS, [bcol[f] for f in shared]])   # the same objects
    got = load_text().embed([env.instruction])
    words = got["tokens"][0][got["mask"][0]][:TEXT_TOKENS].astype(np.float32)
    rows = tok[MAX_OBJECTS:]
    assert mask[MAX_OBJECTS:].tolist() == [True] * len(words) + [False] * (TEXT_TOKENS - len(words))
    np.testing.assert_array_equal(rows[:len(words), tcol["text:0"]:tcol["text:0"] + TEXT_DIM], words)
    assert rows[:len(words), tcol["instruction"]].all() and not tok[:MAX_OBJECTS, tcol["instruction"]].any()
    assert scene_binding((BINDING_TEXT_TOKENS, BINDING_TEXT_DIM)) == "text" and scene_binding((MAX_OBJECTS, DIM)) is False
    with pytest.raises(PrivilegedError, match="no DustBench scene tokens have shape"):
        scene_binding((3, 3))
    emb, _ = datasets   # by replay through the CLI, and a policy trained on them acts on the same layout
    assert cli.main(["privileged", str(emb), "-o", str(tmp_path / "text"), "--binding-text"]) == 0
    m = load_manifest(tmp_path / "text")["privileged"]
    assert (m["tokens"], m["dim"], m["binding"]) == (BINDING_TEXT_TOKENS, BINDING_TEXT_DIM, "text")
    t = Trainer(load(base={"out": str(tmp_path / "run"), "preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0,
                           "condition": "privileged", "data": [{"path": str(tmp_path / "text")}],
                           "arch": {"cond_whiten": True}}))
    # arch.cond_whiten whitens the MiniLM channels of the instruction's rows, and nothing else
    assert [b["channels"] for b in t.whitening["blocks"]] == [[tcol["text:0"], tcol["text:0"] + TEXT_DIM]]
    t.fit()
    report = evaluate(tmp_path / "run", tasks=["open_drawer"], embodiment=CART, episodes=1, out=tmp_path / "eval")
    assert report["settings"][0]["overall"]["episodes"] == 1
    with pytest.raises(SystemExit):
        cli.main(["privileged", str(emb), "-o", str(tmp_path / "both"), "--binding", "--binding-text"])


def test_the_word_binding_tokens_carry_the_instructions_words_and_places(datasets, tmp_path):
    from dustdata.sim.dustbench.privileged import BINDING_WORDS_DIM, BINDING_WORDS_FEATURES, WORDS

    wcol = {f: i for i, f in enumerate(BINDING_WORDS_FEATURES)}
    env = make_env("press_button", CART, 4)
    env.reset(render=False)
    tok, mask = observe(env, binding="words")
    text, text_mask = observe(env, binding="text")
    said = env.instruction.split()
    assert tok.shape == (BINDING_TEXT_TOKENS, BINDING_WORDS_DIM) and BINDING_WORDS_FEATURES[-1] == "valid"
    assert set(said) <= set(WORDS)
    assert mask[MAX_OBJECTS:].tolist() == [True] * len(said) + [False] * (TEXT_TOKENS - len(said))
    assert mask[:MAX_OBJECTS].tolist() == text_mask[:MAX_OBJECTS].tolist()   # the same objects as the text layout
    for i, w in enumerate(said):   # each word's row: its one-hot, its place, and the instruction's flags
        row = tok[MAX_OBJECTS + i]
        assert row[wcol[f"word:{w}"]] == 1 and row[wcol[f"place:{i}"]] == 1 and row[wcol["instruction"]] == 1
        assert row[[j for f, j in wcol.items() if f.startswith(("word:", "place:"))]].sum() == 2
    assert scene_binding(tok.shape) == "words"
    emb, _ = datasets
    assert cli.main(["privileged", str(emb), "-o", str(tmp_path / "words"), "--binding-words"]) == 0
    m = load_manifest(tmp_path / "words")["privileged"]
    assert (m["dim"], m["binding"], m["features"]) == (BINDING_WORDS_DIM, "words", list(BINDING_WORDS_FEATURES))


def test_the_opened_drawer_shows_in_its_joint_over_the_episode(datasets):
    _, priv = datasets
    toks = [decode_npy(m["privileged.npy"]) for k, m in samples(priv) if k.startswith("open_drawer")]
    target = int(np.argmax(toks[0][:2, COL["role:target"]]))
    joint = np.array([t[target, COL["joint"]] for t in toks], np.float32)
    assert joint[0] < 0.2 and joint[-1] > 0.1 / 0.14 - 0.01   # success: out more than 10 cm of its 14


def test_a_recording_that_does_not_replay_is_refused_with_its_step():
    env = make_env("press_button", CART, 4)
    obs = env.reset(render=False)
    states, actions = [obs["state"]], []
    for _ in range(6):
        actions.append(np.array([0.45, 0.1, 0.1, 1.0], np.float32))
        obs, _, _ = env.step(actions[-1], render=False)
        states.append(obs["state"])
    tokens, masks = replay("press_button", CART, 4, np.array(states[:6]), np.array(actions), where="ep")
    assert tokens.shape == (6, MAX_OBJECTS, DIM) and masks[:, :3].all() and not masks[:, 3:].any()
    wrong = np.array(actions)
    wrong[2, 0] += 0.05
    with pytest.raises(PrivilegedError, match=r"ep: step 3: the replayed state differs"):
        replay("press_button", CART, 4, np.array(states[:6]), wrong, where="ep")
    with pytest.raises(PrivilegedError, match="not a DustBench recording name"):
        episode_source("logs/run_01.mcap")
    assert episode_source("x/stack_cube_00017.mcap") == ("stack_cube", 17)


def test_add_members_refuses_to_overwrite(datasets, tmp_path):
    emb, priv = datasets
    with pytest.raises(DatasetError, match="is the source dataset"):
        add_members(emb, emb, lambda s: [{} for _ in s])
    with pytest.raises(DatasetError, match="holds a dataset already"):
        add_members(emb, priv, lambda s: [{} for _ in s])
    with pytest.raises(DatasetError, match="member sets for"):
        add_members(emb, tmp_path / "x", lambda s: [])
    assert not (tmp_path / "x" / "manifest.json").exists()


def test_the_loader_serves_the_scene_tokens_as_the_condition(datasets):
    emb, priv = datasets
    spec = MixtureSpec.from_config([{"path": str(priv)}], condition="privileged", cameras=["side", "wrist"])
    assert spec.info()["N_c"] == MAX_OBJECTS and spec.info()["D_c"] == DIM and spec.layout.cameras == ()
    batch = next(iter(make_loader(spec, 8, num_workers=0, seed=0)))
    by_key = {k: decode_npy(m["privileged.npy"]) for k, m in samples(priv)}
    for i, key in enumerate(batch["keys"]):
        np.testing.assert_array_equal(batch["cond"][i].numpy(), by_key[key].astype(np.float32))
        np.testing.assert_array_equal(batch["cond_mask"][i].numpy(), by_key[key][:, -1] > 0.5)
    assert batch["future"].abs().sum() > 0   # the world-model target is still the target camera's embedding
    with pytest.raises(LoaderError, match="has no privileged scene state"):
        MixtureSpec.from_config([{"path": str(emb)}], condition="privileged")


def test_a_privileged_policy_trains_acts_on_the_scene_and_evaluates(datasets, tmp_path):
    _, priv = datasets
    cfg = load(base={"out": str(tmp_path / "run"), "preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0,
                     "condition": "privileged", "data": [{"path": str(priv)}]})
    Trainer(cfg).fit()
    with pytest.raises(ConfigError, match="cond_film FiLMs frame tokens by the instruction"):   # no frames, no text
        Trainer(load(base={**cfg.to_dict(), "out": str(tmp_path / "film"), "cond_film": True}))
    with pytest.raises(ConfigError, match="cond_query reads the frame tokens with the instruction as query"):
        Trainer(load(base={**cfg.to_dict(), "out": str(tmp_path / "query"), "cond_query": True}))
    with pytest.raises(ConfigError, match="instruction_dropout masks the instruction's own tokens"):   # roles
        Trainer(load(base={**cfg.to_dict(), "out": str(tmp_path / "drop"), "instruction_dropout": 0.1}))
    with pytest.raises(ConfigError, match="arch.cond_whiten whitens frozen frame, text or VLM features"):   # one-hots
        Trainer(load(base={**cfg.to_dict(), "out": str(tmp_path / "white"), "arch": {"cond_whiten": True}}))
    policy = Policy.load(tmp_path / "run")
    assert policy.privileged and policy.cameras == []
    env = make_env("press_button", CART, 4)
    obs = env.reset(render=False)
    with pytest.raises(PolicyError, match="pass scene= of shape"):
        policy.act({}, obs["state"], obs["instruction"])
    chunk = policy.act({}, obs["state"], obs["instruction"], scene=observe(env)[0])
    assert chunk.shape == (policy.chunk, 4) and np.isfinite(chunk).all()
    report = evaluate(tmp_path / "run", tasks=["press_button"], embodiment=CART, episodes=1, out=tmp_path / "eval")
    assert report["settings"][0]["overall"]["episodes"] == 1
