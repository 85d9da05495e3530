"""pipelines/data.py and condition.py: the batch contract from embedded datasets (pairing t with t+k,
normalization, padding and masks, mixtures, rank split, determinism and exact resume, refusals)."""
import itertools
import json
import logging
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from conftest import read_members
from dustdata import stats as dstats
from dustdata.convert import run, synthetic
from dustdata.embed.run import embed
from dustdata.embodiment import Embodiment
from dustdata.samples import decode_npy, episode_of, sample_key
from dustdata.shards.manifest import read_episodes
from dustdata.shards.writer import DatasetWriter
from pipelines.condition import ConditionLayout, build_condition, pool_grid
from pipelines.data import LoaderError, MixtureSpec, Normalizer, loader_state, make_loader

SIZE = (48, 64)


def build(root: Path, embodiment="franka_fr3_joint", episodes=3, frames=20, seed=0, stats=True,
          embedder="tiny", **writer) -> Path:
    """A synthetic dataset written by the real writer, with stats and embeddings; -> the embedded folder."""
    src = root / "src"
    with DatasetWriter(src, settings={"converter": "synthetic", "seed": seed}, max_shard_samples=frames, **writer) as w:
        run(synthetic.sources(episodes, seed), synthetic.reader(Embodiment.resolve(embodiment), frames, SIZE), w)
    if stats:
        dstats.write(src, dstats.compute(src))
    if embedder is None:
        return src
    embed(src, root / "emb", embedder=embedder)
    return root / "emb"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets")

    class D:
        franka = build(root / "franka")                        # 3 episodes x 20 frames, one per shard
        franka_b = build(root / "franka_b", seed=1)
        six = build(root / "six", episodes=6, frames=10)      # 6 shards
        widowx = build(root / "widowx", "widowx_bridge", episodes=2, frames=10)
        video = build(root / "video", "video_only", episodes=2, frames=10)
    return D


def members(root: Path) -> dict[str, dict[str, bytes]]:
    """key -> {suffix: bytes} over every shard of a dataset."""
    out = {}
    for s in json.loads((root / "manifest.json").read_text())["shards"]:
        for name, blob in read_members(root / s["path"]):
            key, _, suffix = name.partition(".")
            out.setdefault(key, {})[suffix] = blob
    return out


def take(spec, n, **kw):
    kw.setdefault("num_workers", 0)
    return list(itertools.islice(make_loader(spec, **kw), n))


def same(a: list[dict], b: list[dict]) -> bool:
    return all(x["keys"] == y["keys"] and all(torch.equal(x[k], y[k]) for k in x if k != "keys")
               for x, y in zip(a, b, strict=True))


def test_future_is_the_target_embedding_of_t_plus_k_and_the_episode_end_pairs_with_the_last_frame(data, monkeypatch):
    import cv2

    def no_jpeg(*_):
        raise AssertionError("embedded mode decoded a JPEG")

    monkeypatch.setattr(cv2, "imdecode", no_jpeg)
    spec = MixtureSpec.from_config([{"path": str(data.franka)}], vision_grid=8, max_text_tokens=16)
    info = spec.info()
    assert (info["k"], info["N_v"], info["D_v"], info["D_t"]) == (16, 64, 64, 384)
    assert info["N_c"] == 2 * 64 + 16 and info["D_c"] == 64 + 384 + 3 and info["cameras"] == ["side", "wrist"]
    raw = members(data.franka)
    table = load_file(data.franka / "instructions.safetensors")
    index = json.loads((data.franka / "instructions.json").read_text())
    batches = take(spec, 5, batch_size=12)  # 60 samples: the first pass, one block, every sample once
    keys = [k for b in batches for k in b["keys"]]
    assert sorted(keys) == sorted(raw)
    ends = 0
    for b in batches:
        for i, key in enumerate(b["keys"]):
            ep, t = episode_of(key), int(key.rsplit("_", 1)[1])
            want = raw[sample_key(ep, min(t + 16, 19))]["side.emb.npy"]
            np.testing.assert_array_equal(b["future"][i].numpy(), decode_npy(want).astype(np.float32))
            ends += t + 16 > 19
            for c, cam in enumerate(("side", "wrist")):
                np.testing.assert_array_equal(b["cond"][i, 64 * c:64 * (c + 1), :64].numpy(),
                                              decode_npy(raw[key][f"{cam}.emb.npy"]).astype(np.float32))
            row = index[raw[key]["instruction.txt"].decode()]
            n = int(table["mask"][row].sum())
            assert b["cond_mask"][i, 128:].tolist() == [True] * min(n, 16) + [False] * (16 - min(n, 16))
            np.testing.assert_array_equal(b["cond"][i, 128:128 + min(n, 16), 64:448].numpy(),
                                          table["tokens"][row, :min(n, 16)].astype(np.float32))
            state, action = spec.normalizer.normalize("franka_fr3_joint", decode_npy(raw[key]["state.npy"]),
                                                      decode_npy(raw[key]["action.npy"]))
            np.testing.assert_array_equal(b["state"][i].numpy(), state)
            np.testing.assert_array_equal(b["action"][i].numpy(), action)
            steps = decode_npy(raw[key]["action_mask.npy"])
            assert (b["action_mask"][i].numpy() == steps[:, None]).all() and b["future_mask"][i]
    assert ends == 3 * 16  # t = 4..19 of each episode pair with frame 19


def test_vision_grid_4_pools_cond_and_future_2x2(data):
    spec8 = MixtureSpec.from_config([{"path": str(data.franka)}], vision_grid=8)
    spec4 = MixtureSpec.from_config([{"path": str(data.franka)}], vision_grid=4, max_text_tokens=4)
    assert (spec4.info()["N_v"], spec4.info()["N_c"]) == (16, 2 * 16 + 4)
    b8, b4 = take(spec8, 1, batch_size=6)[0], take(spec4, 1, batch_size=6)[0]
    assert b8["keys"] == b4["keys"]
    np.testing.assert_allclose(b4["future"].numpy(), pool_grid(b8["future"].numpy(), 4), rtol=1e-6)
    np.testing.assert_allclose(b4["cond"][:, 16:32, :64].numpy(), pool_grid(b8["cond"][:, 64:128, :64].numpy(), 4),
                               rtol=1e-6)
    assert b4["cond_mask"][:, 32:].sum(1).max() <= 4


def test_build_condition_layout_one_hot_padding_and_truncation():
    rng = np.random.default_rng(0)
    lay = ConditionLayout(("a", "b", "c"), vision_dim=5, text_dim=3, grid=4, max_text_tokens=4)
    frames = {"a": rng.normal(size=(2, 64, 5)), "c": rng.normal(size=(2, 64, 5))}
    text = rng.normal(size=(2, 6, 3))
    text_mask = np.array([[1, 1, 1, 1, 1, 0], [1, 1, 0, 0, 0, 0]], bool)
    cond, mask = build_condition(frames, text, text_mask, lay, frame_mask={"c": np.array([True, False])})
    assert cond.shape == (2, 3 * 16 + 4, 5 + 3 + 4) and cond.dtype == np.float32
    np.testing.assert_allclose(cond[:, :16, :5], frames["a"].reshape(2, 4, 2, 4, 2, 5).mean((2, 4)).reshape(2, 16, 5),
                               atol=1e-6)
    assert mask[:, :16].all() and not mask[:, 16:32].any() and mask[0, 32:48].all() and not mask[1, 32:48].any()
    assert mask[:, 48:].tolist() == [[True] * 4, [True, True, False, False]]
    np.testing.assert_allclose(cond[0, 48:52, 5:8], text[0, :4], atol=1e-6)
    # Padding is all zero; each real token carries its source's one-hot and no other block.
    assert not cond[~mask].any()
    src = np.repeat(np.arange(4), [16, 16, 16, 4])
    for i in range(2):
        real = mask[i]
        np.testing.assert_array_equal(cond[i, real, 8:], np.eye(4)[src[real]])
        assert not cond[i, :48, 5:8].any() and not cond[i, 48:, :5].any()
    one, one_mask = build_condition({"a": frames["a"][0], "c": frames["c"][0]}, text[0], text_mask[0], lay)
    np.testing.assert_array_equal(one, cond[0])
    np.testing.assert_array_equal(one_mask, mask[0])
    assert ConditionLayout.from_dict(json.loads(json.dumps(lay.to_dict()))) == lay
    with pytest.raises(ValueError, match="camera 'z' is not in the condition layout"):
        build_condition({"z": frames["a"]}, text, text_mask, lay)


NORMS = {"min_max": 2, "q99": 2, "mean_std": 2, "binary": 1, "none": 1}


def test_normalizer_round_trips_every_norm_kind_and_serialises():
    spec = dict(Embodiment.resolve("franka_fr3_joint").spec, name="all_norms", id=99)
    fields = [{"name": n, "dim": d, "kind": "absolute", "norm": n} for n, d in NORMS.items()]
    spec = dict(spec, state=fields, action=fields)
    emb = Embodiment.from_spec(spec)
    rng = np.random.default_rng(0)
    values = rng.normal(3.0, 2.0, (500, 8)).astype(np.float32)
    values[:, 6] = rng.integers(0, 2, 500)  # binary
    values[:, 1] = 0.25                     # a constant min_max dim
    summary = dstats.summarize(values, emb.dim_names("state"))
    norm = Normalizer.from_stats({"all_norms": emb}, {"all_norms": {"state": summary, "action": summary}})
    state = norm.normalize("all_norms", values)[0]
    assert state[:, 0].min() == pytest.approx(-1, abs=1e-6) and state[:, 0].max() == pytest.approx(1, abs=1e-6)
    assert (state[:, 1] == 0).all()                                     # constant dim: no division by zero
    assert state[:, 2:4].min() == -1 and state[:, 2:4].max() == 1      # q99: clipped to [-1, 1]
    assert (np.abs(state[:, 2:4]) == 1).mean() == pytest.approx(0.02, abs=0.01)
    np.testing.assert_allclose(state[:, 4:6].mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(state[:, 4:6].std(0), 1, atol=1e-4)
    assert set(state[:, 6].tolist()) == {-1.0, 1.0}
    np.testing.assert_array_equal(state[:, 7], values[:, 7])           # none
    # denormalize(normalize(x)) == x wherever q99 did not clip, for a [k, d_a] chunk too; by name or id.
    inside = values[(values[:, 2:4] >= summary["q01"][2:4]).all(1) & (values[:, 2:4] <= summary["q99"][2:4]).all(1)]
    np.testing.assert_allclose(norm.denormalize_action(99, norm.normalize(99, inside, inside)[1]), inside,
                               rtol=1e-5, atol=1e-5)
    chunk = norm.normalize("all_norms", inside[:1], inside[None, :16])[1]
    np.testing.assert_allclose(norm.denormalize_action("all_norms", chunk)[0], inside[:16], rtol=1e-5, atol=1e-5)
    padded = np.concatenate([state, np.zeros((500, 3), np.float32)], 1)  # the model's padded output
    assert norm.denormalize_action("all_norms", padded).shape == (500, 8)
    again = Normalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
    np.testing.assert_array_equal(again.normalize("all_norms", values)[0], state)


def test_statistics_of_one_embodiment_in_several_datasets_join_exactly_where_they_can():
    from pipelines.normalize import combine

    values = np.random.default_rng(1).normal(2.0, 3.0, (900, 3))
    names = ["a", "b", "c"]
    whole = dstats.summarize(values, names)
    joint = combine([dstats.summarize(values[:100], names), dstats.summarize(values[100:], names)])
    for key in ("mean", "std", "min", "max"):
        np.testing.assert_allclose(joint[key], whole[key], rtol=1e-9)
    assert (np.array(joint["q01"]) <= whole["q01"]).all() and (np.array(joint["q99"]) >= whole["q99"]).all()


def test_an_embodiment_in_two_datasets_is_normalized_with_their_joint_statistics(data):
    spec = MixtureSpec.from_config([{"path": str(data.franka)}, {"path": str(data.franka_b)}])
    raw = [decode_npy(m["state.npy"]) for root in (data.franka, data.franka_b) for m in members(root).values()]
    values = np.stack(raw)
    state = spec.normalizer.normalize("franka_fr3_joint", values)[0]
    np.testing.assert_allclose(state[:, :7].min(0), -1, atol=1e-5)  # min_max over the union of both
    np.testing.assert_allclose(state[:, :7].max(0), 1, atol=1e-5)


def test_two_embodiment_mixture_pads_state_and_action_with_masks(data):
    spec = MixtureSpec.from_config([{"path": str(data.franka)}, {"path": str(data.widowx)}, {"path": str(data.video)}],
                                   vision_grid=4)
    info = spec.info()
    assert (info["d_s"], info["d_a"]) == (8, 8)
    assert info["embodiments"] == {"franka_fr3_joint": {"id": 1, "state_dim": 8, "action_dim": 8},
                                   "widowx_bridge": {"id": 2, "state_dim": 7, "action_dim": 7},
                                   "video_only": {"id": 0, "state_dim": 0, "action_dim": 0}}
    cams = info["cameras"]
    assert cams == ["side", "wrist", "images0", "images1", "images2", "images3", "image"]
    own = {1: ["side", "wrist"], 2: ["images0", "images1", "images2", "images3"], 0: ["image"]}
    dims = {1: 8, 2: 7, 0: 0}
    seen = Counter()
    for b in take(spec, 6, batch_size=16):
        for i, e in enumerate(b["embodiment"].tolist()):
            seen[e] += 1
            d = dims[e]
            assert b["state_mask"][i].tolist() == [True] * d + [False] * (8 - d)
            assert not b["state"][i, d:].any() and not b["action"][i, :, d:].any()
            assert not b["action_mask"][i, :, d:].any()
            if e == 0:
                assert not b["action"][i].any() and not b["action_mask"][i].any()
            else:
                assert b["action_mask"][i, 0, :d].all()
            cam_rows = b["cond_mask"][i, :16 * len(cams)].view(len(cams), 16)
            assert [c for c, r in zip(cams, cam_rows) if r.any()] == own[e] and cam_rows[cam_rows.any(1)].all()
            assert b["future_mask"][i] and b["future"][i].abs().sum() > 0
    assert set(seen) == {0, 1, 2}


def test_fixed_padding_dims_for_a_mixture_with_smaller_embodiments(data):
    video = MixtureSpec.from_config([{"path": str(data.video)}], max_state_dim=8, max_action_dim=8)
    assert (video.info()["d_s"], video.info()["d_a"]) == (8, 8)
    b = take(video, 1, batch_size=4)[0]
    assert b["state"].shape == (4, 8) and b["action"].shape == (4, 16, 8) and not b["action_mask"].any()
    with pytest.raises(LoaderError, match=r"max_action_dim=6 is smaller than the action of franka_fr3_joint \(8 dim"):
        MixtureSpec.from_config([{"path": str(data.franka)}], max_action_dim=6)


def test_cameras_option_keeps_only_the_chosen_cameras(data):
    spec = MixtureSpec.from_config([{"path": str(data.franka)}], cameras=["wrist"], vision_grid=4)
    assert spec.info()["cameras"] == ["wrist"] and spec.info()["N_c"] == 16 + 16
    b = take(spec, 1, batch_size=4)[0]
    assert b["cond_mask"][:, :16].all() and b["future"].abs().sum() > 0  # the target stays the side camera
    with pytest.raises(LoaderError, match="cameras top: none is in the mixture's datasets"):
        MixtureSpec.from_config([{"path": str(data.franka)}], cameras=["top"])
    # a camera only another stage's data has (a layout shared with pretraining) is padding, with a warning
    shared = MixtureSpec.from_config([{"path": str(data.franka)}], cameras=["side", "ego_view"], vision_grid=4)
    b = take(shared, 1, batch_size=4)[0]
    assert b["cond_mask"][:, :16].all() and not b["cond_mask"][:, 16:32].any()


def test_mixture_weights_are_respected(data):
    spec = MixtureSpec.from_config([{"path": str(data.franka), "weight": 3.0}, {"path": str(data.franka_b)}],
                                   vision_grid=4)
    keys = [k for b in take(spec, 40, batch_size=16) for k in b["keys"]]
    share = sum(k.startswith("synthetic_000_") for k in keys) / len(keys)
    assert share == pytest.approx(0.75, abs=0.05)


def test_a_starts_entry_draws_each_episodes_first_steps_with_their_own_pairs(data):
    whole = MixtureSpec.from_config([{"path": str(data.six)}], vision_grid=4)
    starts = MixtureSpec.from_config([{"path": str(data.six), "starts": 3}], vision_grid=4)
    assert starts.samples == 6 * 3 and whole.samples == 60
    assert starts.fingerprint != whole.fingerprint
    got = take(starts, 6, batch_size=9)
    keys = [k for b in got for k in b["keys"]]
    assert {int(k.rsplit("_", 1)[1]) for k in keys} == {0, 1, 2}
    # each batch carries each sample's step in its episode (what arch.cond_aux_starts reads)
    assert all(b["t"].tolist() == [int(k.rsplit("_", 1)[1]) for k in b["keys"]] for b in got)
    assert len(set(keys)) == 18 and Counter(keys).most_common(1)[0][1] == 3   # 54 draws: 3 passes of 18
    # each drawn sample is the sample the whole stream gives under its key (its state, frames and future)
    by_key = {}
    for b in take(whole, 12, batch_size=10):
        for i, k in enumerate(b["keys"]):
            by_key[k] = {n: v[i] for n, v in b.items() if torch.is_tensor(v)}
    for b in got:
        for i, k in enumerate(b["keys"]):
            assert all(torch.equal(v[i], by_key[k][n]) for n, v in b.items() if torch.is_tensor(v))
    # beside the whole entry: a fifth of the draws come from it, so the first 3 steps make 0.8 * 0.3 + 0.2
    both = MixtureSpec.from_config([{"path": str(data.six), "weight": 4.0}, {"path": str(data.six), "starts": 3}],
                                   vision_grid=4)
    ts = [int(k.rsplit("_", 1)[1]) for b in take(both, 40, batch_size=16) for k in b["keys"]]
    assert np.mean(np.array(ts) < 3) == pytest.approx(0.44, abs=0.06)
    args = dict(batch_size=7, seed=3, shuffle=4)   # blocks of two shards' starts
    fresh = take(both, 12, **args)
    assert same(fresh[9:], take(both, 3, **args, start_batch=9))
    for bad in (-1, 1.5, True):
        with pytest.raises(LoaderError, match="starts must be a whole number"):
            MixtureSpec.from_config([{"path": str(data.six), "starts": bad}])


def test_a_decisions_entry_draws_the_steps_after_each_start_and_gripper_change(data):
    # the decision points: each episode's start and each step whose gripper command differs from the step before's
    command = {}
    for key, m in members(data.franka).items():
        meta = json.loads(m["meta.json"])
        command[(meta["episode"], meta["t"])] = (key, decode_npy(m["action.npy"])[0, -1] > 0.5)
    points = {(ep, t) for (ep, t), (_, c) in command.items() if t == 0 or c != command[(ep, t - 1)][1]}
    assert len(points) > 3   # the fixture's grippers change at least once
    want = {key for (ep, t), (key, _) in command.items() if any((ep, t - j) in points for j in range(3))}
    spec = MixtureSpec.from_config([{"path": str(data.franka), "decisions": 3}], vision_grid=4)
    assert spec.samples == len(want) < 60
    keys = [k for b in take(spec, 12, batch_size=8) for k in b["keys"]]
    assert set(keys) == want and Counter(keys).most_common(1)[0][1] <= -(-96 // len(want)) + 1
    assert spec.fingerprint not in (MixtureSpec.from_config([{"path": str(data.franka)}], vision_grid=4).fingerprint,
                                    MixtureSpec.from_config([{"path": str(data.franka), "starts": 3}],
                                                            vision_grid=4).fingerprint)
    # each drawn sample is the one the whole stream gives under its key; a resumed stream gives the same batches
    whole = MixtureSpec.from_config([{"path": str(data.franka)}], vision_grid=4)
    by_key = {}
    for b in take(whole, 10, batch_size=10):
        for i, k in enumerate(b["keys"]):
            by_key[k] = {n: v[i] for n, v in b.items() if torch.is_tensor(v)}
    got = take(spec, 6, batch_size=5, seed=2, shuffle=7)
    assert all(torch.equal(v[i], by_key[k][n]) for b in got for i, k in enumerate(b["keys"])
               for n, v in b.items() if torch.is_tensor(v))
    assert same(got[4:], take(spec, 2, batch_size=5, seed=2, shuffle=7, start_batch=4))
    for bad, match in ((-1, "decisions must be a whole number"), (True, "decisions must be a whole number")):
        with pytest.raises(LoaderError, match=match):
            MixtureSpec.from_config([{"path": str(data.franka), "decisions": bad}])
    with pytest.raises(LoaderError, match="starts or decisions, not both"):
        MixtureSpec.from_config([{"path": str(data.franka), "decisions": 2, "starts": 2}])
    with pytest.raises(LoaderError, match="no samples with actions"):
        MixtureSpec.from_config([{"path": str(data.video), "decisions": 2}])


def test_a_subset_entry_draws_only_its_shards_and_oversamples_them_beside_the_whole(data):
    whole = MixtureSpec.from_config([{"path": str(data.six)}], vision_grid=4)
    sub = MixtureSpec.from_config([{"path": str(data.six), "subset": [4, 1]}], vision_grid=4)
    shard_of = {e["uid"]: int(e["shard"].rsplit("-", 1)[1].split(".")[0]) for e in read_episodes(data.six)}
    assert sub.samples == 20 and sub.fingerprint != whole.fingerprint
    got = take(sub, 5, batch_size=8)
    assert {shard_of[episode_of(k)] for b in got for k in b["keys"]} == {1, 4}
    by_key = {}   # each drawn sample is the one the whole stream gives under its key
    for b in take(whole, 12, batch_size=10):
        for i, k in enumerate(b["keys"]):
            by_key[k] = {n: v[i] for n, v in b.items() if torch.is_tensor(v)}
    assert all(torch.equal(v[i], by_key[k][n]) for b in got for i, k in enumerate(b["keys"])
               for n, v in b.items() if torch.is_tensor(v))
    # beside the whole entry at equal weight: shards 1 and 4 give half the draws plus a third of the other half
    both = MixtureSpec.from_config([{"path": str(data.six)}, {"path": str(data.six), "subset": [1, 4]}],
                                   vision_grid=4)
    shards = [shard_of[episode_of(k)] for b in take(both, 40, batch_size=16) for k in b["keys"]]
    assert np.mean(np.isin(shards, [1, 4])) == pytest.approx(0.5 + 0.5 / 3, abs=0.06)
    assert same(take(both, 12, batch_size=7, seed=3)[9:], take(both, 3, batch_size=7, seed=3, start_batch=9))
    for bad, says in (([6], "index 6 is out of range: the manifest lists 6 shards"), ([1, 1], "a shard twice"),
                      ([], "non-empty list"), ("1", "non-empty list"), ([True], "non-empty list")):
        with pytest.raises(LoaderError, match=says):
            MixtureSpec.from_config([{"path": str(data.six), "subset": bad}])
    with pytest.raises(LoaderError, match="one dataset's shard indices"):
        MixtureSpec.from_config([{"path": [str(data.six), str(data.franka)], "subset": [0]}])


def test_an_entry_without_actions_keeps_its_frames_and_future_and_masks_its_actions(data):
    spec = MixtureSpec.from_config([{"path": str(data.franka)}, {"path": str(data.widowx), "actions": False}],
                                   vision_grid=4)
    plain = MixtureSpec.from_config([{"path": str(data.franka)}, {"path": str(data.widowx)}], vision_grid=4)
    assert spec.fingerprint != plain.fingerprint
    assert spec.info()["embodiments"] == plain.info()["embodiments"]   # its embodiment keeps its slot and stats
    widowx, seen = spec.info()["embodiments"]["widowx_bridge"]["id"], Counter()
    for b, p in zip(take(spec, 4, batch_size=16), take(plain, 4, batch_size=16), strict=True):
        assert b["keys"] == p["keys"]   # the same draws: only the widowx samples' actions leave
        for i, e in enumerate(b["embodiment"].tolist()):
            seen[e] += 1
            if e == widowx:   # no action; its state, frames and future as before
                assert not b["action"][i].any() and not b["action_mask"][i].any() and p["action_mask"][i].any()
            else:
                assert torch.equal(b["action"][i], p["action"][i]) and torch.equal(b["action_mask"][i], p["action_mask"][i])
            for k in ("state", "state_mask", "cond", "cond_mask", "future", "future_mask"):
                assert torch.equal(b[k][i], p[k][i])
    assert len(seen) == 2 and widowx in seen   # both entries drawn
    with pytest.raises(LoaderError, match="actions must be true or false"):
        MixtureSpec.from_config([{"path": str(data.franka), "actions": "no"}])


def test_action_trim_end_masks_each_episodes_last_steps_out_of_every_chunk(data):
    whole = MixtureSpec.from_config([{"path": str(data.six)}], vision_grid=4)
    trimmed = MixtureSpec.from_config([{"path": str(data.six)}], vision_grid=4, trim_end=3)
    assert trimmed.fingerprint != whole.fingerprint and trimmed.samples == whole.samples
    a, b = take(whole, 4, batch_size=15), take(trimmed, 4, batch_size=15)
    assert all(x["keys"] == y["keys"] for x, y in zip(a, b))
    k, length, checked = whole.k, 10, 0   # six episodes of 10 frames
    for x, y in zip(a, b):
        for i, t in enumerate(x["t"].tolist()):
            keep = torch.tensor([t + j < length - 3 for j in range(k)])[:, None]
            # the chunk rows inside the last 3 steps lose their target; the others, state, frames and future stay
            assert torch.equal(y["action_mask"][i], x["action_mask"][i] & keep)
            assert torch.equal(y["action"][i], x["action"][i]) and torch.equal(y["future"][i], x["future"][i])
            checked += int(not torch.equal(y["action_mask"][i], x["action_mask"][i]))
    assert checked > 0   # samples whose chunk reaches into the tail were drawn, and lost those rows
    from pipelines.config import load
    from pipelines.train import mixture_spec

    cfg = load(base={"out": "x", "action_trim_end": 3, "data": [{"path": str(data.six)}], "vision_grid": 4})
    assert mixture_spec(cfg).fingerprint == trimmed.fingerprint   # the run's config reaches the loader
    for bad in (-1, 1.5, True):
        with pytest.raises(LoaderError, match="action_trim_end"):
            MixtureSpec.from_config([{"path": str(data.six)}], trim_end=bad)


def test_ranks_read_disjoint_shards_within_a_pass(data, monkeypatch):
    spec = MixtureSpec.from_config([{"path": str(data.six)}], vision_grid=4)
    shard_of = {r["uid"]: r["shard"] for r in read_episodes(data.six)}
    seen = []
    for rank in (0, 1):
        batches = take(spec, 6, batch_size=5, rank=rank, world_size=2)  # 30 samples: this rank's half of a pass
        seen.append({shard_of[episode_of(k)] for b in batches for k in b["keys"]})
    assert len(seen[0]) == len(seen[1]) == 3 and not seen[0] & seen[1]
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert same(take(spec, 2, batch_size=5), take(spec, 2, batch_size=5, rank=1, world_size=2))


@pytest.mark.parametrize("workers", [0, 2])
def test_fixed_seed_is_reproducible_and_resume_is_exact(data, workers):
    spec = MixtureSpec.from_config([{"path": str(data.franka), "weight": 2.0}, {"path": str(data.franka_b)}],
                                   vision_grid=4)
    args = dict(batch_size=6, num_workers=workers, seed=7, shuffle=8)  # blocks of one shard
    loader = make_loader(spec, **args)
    fresh = list(itertools.islice(loader, 20))
    assert same(fresh, take(spec, 20, **args))
    assert not same(fresh[:1], take(spec, 1, **dict(args, seed=8)))
    state = json.loads(json.dumps(loader_state(loader, 5)))
    assert state["start_batch"] == 5
    assert same(fresh[5:10], list(itertools.islice(make_loader(spec, resume=state), 5)))
    assert same(fresh[13:], take(spec, 7, **args, start_batch=13))  # past several blocks of each source
    other = MixtureSpec.from_config([{"path": str(data.franka)}], vision_grid=4)
    with pytest.raises(LoaderError, match="another mixture"):
        make_loader(other, resume=state)
    with pytest.raises(LoaderError, match="of 1 ranks, this run has 2"):
        make_loader(spec, resume=state, rank=0, world_size=2)


def test_resume_skips_the_blocks_before_without_reading_them(data, monkeypatch):
    import pipelines.data

    reads = []
    part = pipelines.data._Reader.part
    monkeypatch.setattr(pipelines.data._Reader, "part", lambda self, d, i: reads.append(i) or part(self, d, i))
    spec = MixtureSpec.from_config([{"path": str(data.six)}], vision_grid=4)
    fresh = take(spec, 8, batch_size=5, shuffle=10)  # 40 samples: blocks of one 10-sample shard
    assert len(reads) == 4
    reads.clear()
    assert same(fresh[6:], take(spec, 2, batch_size=5, shuffle=10, start_batch=6))
    assert len(reads) == 1  # only the block batch 6 starts in


def test_pipe_urls_give_the_same_batches(data):
    shards = [str(p) for p in sorted((data.franka / "shards").glob("*.tar"))]
    piped = MixtureSpec.from_config([{"path": str(data.franka), "shards": [f"pipe:cat {p}" for p in shards]}])
    plain = MixtureSpec.from_config([{"path": str(data.franka)}])
    assert same(take(piped, 3, batch_size=8), take(plain, 3, batch_size=8))
    with pytest.raises(LoaderError, match="1 shard URLs given, the manifest lists 3 shards"):
        MixtureSpec.from_config([{"path": str(data.franka), "shards": shards[:1]}])


def test_local_shards_are_scanned_into_the_samples_webdatasets_stream_gives(data, tmp_path):
    from dustdata.shards.reader import Dataset
    from pipelines.data import _Corrupt, _scan_raws

    ds = Dataset(data.franka)
    wanted = {"meta.json", "state.npy", "action.npy", "side.emb.npy"}
    for shard in ds.shard_paths:
        streamed = [{m: v for m, v in raw.items() if m in wanted or m == "__key__"}
                    for raw in ds.pipeline(decode=False, shards=[str(shard)], split_by_node=False,
                                           split_by_worker=False)]
        scanned = _scan_raws(str(shard), wanted)
        assert len(scanned) == len(streamed) > 0
        assert scanned == streamed   # the same keys, members and bytes, in the same order
        assert all(set(r) == wanted | {"__key__"} for r in scanned)
    cut = tmp_path / "cut.tar"
    cut.write_bytes(ds.shard_paths[0].read_bytes()[:5000])
    with pytest.raises(_Corrupt, match="cut.tar"):
        _scan_raws(str(cut), wanted)


@pytest.mark.parametrize("workers", [0, 2])
def test_a_corrupt_shard_is_skipped_counted_and_logged(data, tmp_path, caplog, workers):
    root = tmp_path / "six"
    shutil.copytree(data.six, root)
    bad = root / "shards" / "shard-000002.tar"
    bad.write_bytes(bad.read_bytes()[:7000])
    spec = MixtureSpec.from_config([{"path": str(root)}], vision_grid=4)
    loader = make_loader(spec, batch_size=10, num_workers=workers)
    with caplog.at_level(logging.WARNING, logger="pipelines.data"):
        batches = list(itertools.islice(loader, 12))  # two passes
    keys = [k for b in batches for k in b["keys"]]
    assert len(keys) == 120 and all(b["state"].shape[0] == 10 for b in batches)
    assert not any(k.startswith("synthetic_000_00002") for k in keys)
    assert {episode_of(k) for k in keys} == {f"synthetic_000_{i:05d}" for i in (0, 1, 3, 4, 5)}
    assert loader.dataset.corrupt_shards >= 2  # once per pass
    if workers == 0:  # worker processes log to their own stderr
        assert "shard-000002.tar: shard skipped" in caplog.text


def test_a_decisions_entry_skips_a_shard_whose_actions_cannot_be_read(data, tmp_path, caplog):
    root = tmp_path / "six"
    shutil.copytree(data.six, root)
    bad = root / "shards" / "shard-000002.tar"
    bad.write_bytes(bad.read_bytes()[:7000])
    with caplog.at_level(logging.WARNING, logger="pipelines.data"):
        spec = MixtureSpec.from_config([{"path": str(root), "decisions": 2}], vision_grid=4)
    assert "shard-000002.tar): shard skipped, its actions cannot be read" in caplog.text
    # its keys are not drawn; every other shard's are the intact dataset's
    whole = MixtureSpec.from_config([{"path": str(data.six), "decisions": 2}], vision_grid=4).sources[0].drawn
    got = {Path(u).name: v for u, v in spec.sources[0].drawn.items()}
    assert got.pop("shard-000002.tar") == frozenset() and whole.pop(str(data.six / "shards" / "shard-000002.tar"))
    assert got == {Path(u).name: v for u, v in whole.items()}
    keys = [k for b in take(spec, 4, batch_size=8) for k in b["keys"]]
    assert keys and not any(k.startswith("synthetic_000_00002") for k in keys)


def test_a_shard_cut_between_samples_is_skipped(data, tmp_path):
    import tarfile

    root = tmp_path / "six"
    shutil.copytree(data.six, root)
    bad = root / "shards" / "shard-000004.tar"
    with tarfile.open(bad) as tar:  # whole samples 0..5 only: the episode is cut
        offset = [m.offset for m in tar if m.name.endswith("000006.side.jpg")][0]
    bad.write_bytes(bad.read_bytes()[:offset] + bytes(1024))
    loader = make_loader(MixtureSpec.from_config([{"path": str(root)}], vision_grid=4), batch_size=10, num_workers=0)
    keys = [k for b in itertools.islice(loader, 6) for k in b["keys"]]
    assert not any(k.startswith("synthetic_000_00004") for k in keys) and loader.dataset.corrupt_shards == 1


def test_live_condition_runs_the_tower_on_the_jpegs(data):
    embedded = MixtureSpec.from_config([{"path": str(data.franka)}], vision_grid=4)
    live = MixtureSpec.from_config([{"path": str(data.franka.parent / "src")}], vision_grid=4, condition="live",
                                   vision="tiny")
    assert live.info()["D_c"] == embedded.info()["D_c"] and live.info()["cameras"] == ["side", "wrist"]
    a, b = take(embedded, 2, batch_size=8), take(live, 2, batch_size=8)
    for x, y in zip(a, b):
        assert x["keys"] == y["keys"]
        np.testing.assert_allclose(y["cond"].numpy(), x["cond"].numpy(), rtol=1e-2, atol=3e-3)
        np.testing.assert_allclose(y["future"].numpy(), x["future"].numpy(), rtol=1e-2, atol=3e-3)
        assert torch.equal(x["cond_mask"], y["cond_mask"]) and torch.equal(x["state"], y["state"])
    with pytest.raises(LoaderError, match="condition='live' needs vision=SPEC"):
        MixtureSpec.from_config([{"path": str(data.franka)}], condition="live")


def test_refusals_name_the_dataset_and_what_to_run(data, make_dataset, tmp_path):
    src = data.franka.parent / "src"
    with pytest.raises(LoaderError, match=rf"^{src}: has no embeddings; run `dustdata embed {src}` first"):
        MixtureSpec.from_config([{"path": str(src)}])
    nostats = make_dataset("nostats", episodes=1, frames=8)
    embed(nostats, tmp_path / "nostats_emb")
    where = tmp_path / "nostats_emb"
    with pytest.raises(LoaderError, match=rf"^{where}: no stats.json .*run `dustdata stats {where}` first$"):
        MixtureSpec.from_config([{"path": str(where)}])
    MixtureSpec.from_config([{"path": str(data.video)}])  # nothing to normalize: no stats needed
    k8 = build(tmp_path / "k8", episodes=1, frames=10, k=8)
    with pytest.raises(LoaderError, match=rf"^{k8}: chunk length k=8, but {data.franka} has k=16"):
        MixtureSpec.from_config([{"path": str(data.franka)}, {"path": str(k8)}])
    with pytest.raises(LoaderError, match="the mixture asks for k=8"):
        MixtureSpec.from_config([{"path": str(data.franka)}], k=8)
    other = build(tmp_path / "other", episodes=1, frames=10, embedder=f"siglip:{small_siglip(tmp_path)}")
    with pytest.raises(LoaderError, match=rf"^{other}: embedded with siglip .*dim 32\), but {data.franka} with tiny "
                                          r".*dim 64\); a mixture needs one embedder"):
        MixtureSpec.from_config([{"path": str(data.franka)}, {"path": str(other)}])
    with pytest.raises(LoaderError, match="weight must be a positive number"):
        MixtureSpec.from_config([{"path": str(data.franka), "weight": 0}])
    with pytest.raises(LoaderError, match="not a dataset folder"):
        MixtureSpec.from_config([{"path": str(tmp_path / "absent")}])


def small_siglip(tmp_path: Path) -> Path:
    from transformers import SiglipVisionConfig, SiglipVisionModel

    torch.manual_seed(1)
    cfg = SiglipVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                             image_size=256, patch_size=16)
    SiglipVisionModel(cfg).save_pretrained(tmp_path / "siglip")
    return tmp_path / "siglip"
