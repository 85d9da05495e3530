"""The `vlm` condition: a frozen local VLM's token states (one LLM layer over the frames and the instruction)
as Phi_t, precomputed into `{key}.cond.npy` or run live, for two architectures built offline (tests/vlm_models.py)."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from dustdata.cli import main
from dustdata.embed import EmbedError
from dustdata.embed.vlm import load_vlm, match_key
from dustdata.samples import decode_jpeg, decode_npy
from dustdata.shards.manifest import load_manifest
from dustdata.validate import validate
from pipelines.config import load
from pipelines.data import LoaderError, MixtureSpec, make_loader
from pipelines.policy import Policy, PolicyError
from test_pipeline_data import build, members
from vlm_models import ARCHITECTURES, save_tiny_vlm


def close(a: np.ndarray, b: np.ndarray) -> None:
    """Equal to a float16 step or two of the tokens' scale."""
    np.testing.assert_allclose(a.astype(np.float32), b.astype(np.float32), rtol=2e-3, atol=2e-4)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("vlms")
    return {arch: save_tiny_vlm(root / arch, arch) for arch in ARCHITECTURES}


@pytest.fixture(scope="module")
def frames_embedded(tmp_path_factory):
    return build(tmp_path_factory.mktemp("franka"), episodes=2, frames=12)   # side + wrist, tiny tower


@pytest.fixture(scope="module")
def conditioned(models, frames_embedded, tmp_path_factory):
    """arch -> the frame-embedded dataset written again with each sample's VLM condition (through the CLI)."""
    root = tmp_path_factory.mktemp("vlm_data")
    out = {}
    for arch, folder in models.items():
        out[arch] = root / arch
        assert main(["embed", str(frames_embedded), "-o", str(out[arch]), "--condition", f"vlm:{folder}",
                     "--batch-size", "5"]) == 0
    return out


def frame(seed, h=48, w=64):
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), np.uint8)


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_the_middle_layer_of_each_architecture_offline_and_batch_independent(models, arch):
    vlm = load_vlm(f"vlm:{models[arch]}")
    assert (vlm.n_layers, vlm.layer, vlm.dim) == (4, 2, 48)   # GR00T's middle layer by default
    p = vlm.provenance()
    assert p["architecture"] == {"llava": "LlavaForConditionalGeneration",
                                 "idefics3": "Idefics3ForConditionalGeneration"}[arch]
    assert p["prompt"]["format"] == ("plain" if arch == "llava" else "chat_template")
    assert p["readout"] == "layer hook" and len(p["weights_sha256"]) == 64 and len(p["processor_sha256"]) == 64
    obs = [([frame(0), frame(1)], "pick up the cube"), ([frame(2), frame(3, 40, 40)], "open the drawer")]
    out = vlm.embed(obs)
    n = out["mask"].sum(1)
    assert out["tokens"].dtype == np.float16 and out["mask"].dtype == bool and out["tokens"].shape[2] == 48
    assert n[0] == vlm.count_tokens([(48, 64), (48, 64)], "pick up the cube")   # the processor alone counts it
    assert not out["tokens"][1, n[1]:].any()                                     # zero past the prompt
    alone = vlm.embed(obs[1:])                                                   # a sample's tokens are its own
    # to float16 rounding: BLAS may sum a batch of 2 in another order than a batch of 1 (it does on the AMD EPYC
    # kind), while padding leaking into a sample would move its tokens by far more
    close(alone["tokens"][0, :n[1]], out["tokens"][1, :n[1]])
    # the hook reads what transformers itself returns as hidden_states[layer], and stops the pass there
    enc = vlm._inputs(obs[:1])
    with torch.no_grad():
        ref = vlm.model(**enc, output_hidden_states=True).hidden_states[2][0].numpy().astype(np.float16)
    close(ref, out["tokens"][0, :n[0]])
    assert load_vlm(f"vlm:{models[arch]}", layer=-1).layer == 4
    with pytest.raises(EmbedError, match="layer 0 is outside"):
        load_vlm(f"vlm:{models[arch]}", layer=0)
    # other images: other tokens (the image tokens come from the frames, not from the text alone)
    assert not np.array_equal(vlm.embed([([frame(5), frame(1)], "pick up the cube")])["tokens"][0], out["tokens"][0])


def test_refusals_name_the_folder_and_never_download(models, tmp_path):
    with pytest.raises(EmbedError, match="hub id.*nothing is downloaded"):
        load_vlm("vlm:HuggingFaceTB/SmolVLM-256M-Instruct")
    with pytest.raises(EmbedError, match="not a local folder; nothing is downloaded"):
        load_vlm("vlm:https://huggingface.co/x/y")
    (tmp_path / "empty").mkdir()
    with pytest.raises(EmbedError, match="no config.json"):
        load_vlm(f"vlm:{tmp_path / 'empty'}")
    with pytest.raises(EmbedError, match=r"layer 9 is outside the language model's 1\.\.4"):
        load_vlm(f"vlm:{models['llava']}", layer=9)
    custom = tmp_path / "custom"
    shutil.copytree(models["llava"], custom)
    cfg = json.loads((custom / "config.json").read_text())
    cfg.update(architectures=["MyVLM"], auto_map={"AutoModelForImageTextToText": "modeling_my.MyVLM"})
    (custom / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(EmbedError, match="custom code in the folder; pass --trust-remote-code"):
        load_vlm(f"vlm:{custom}")
    cfg.pop("auto_map")   # a class name transformers lacks, no custom code: the auto class of its model_type
    (custom / "config.json").write_text(json.dumps(cfg))
    assert load_vlm(f"vlm:{custom}").architecture == "LlavaForConditionalGeneration"


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_precomputed_members_manifest_and_validate(models, frames_embedded, conditioned, arch, shardtools, capsys):
    out = conditioned[arch]
    m = load_manifest(out)
    c = m["condition"]
    vlm = load_vlm(f"vlm:{models[arch]}")
    assert c["backend"] == "vlm" and c["weights_sha256"] == vlm.weights_sha256 and c["layer"] == 2
    assert c["cameras"] == ["side", "wrist"] and c["dim"] == 48 and c["member"] == "cond.npy"
    assert c["image_tokens"] == {"side": vlm.image_tokens((48, 64)), "wrist": vlm.image_tokens((48, 64))}
    assert m["embedder"] == load_manifest(frames_embedded)["embedder"]   # the frame embeddings travel along
    before, after = members(frames_embedded), members(out)
    lengths = []
    for key, mem in after.items():
        assert {s: v for s, v in mem.items() if s != "cond.npy"} == before[key]
        cond = decode_npy(mem["cond.npy"])
        lengths.append(len(cond))
        assert cond.dtype == np.float16 and cond.shape[1] == 48
        if key == sorted(after)[0]:   # the stored tokens are the VLM's over that sample's frames and instruction
            got = vlm.embed([([decode_jpeg(mem["side.jpg"]), decode_jpeg(mem["wrist.jpg"])],
                              mem["instruction.txt"].decode())])
            assert np.array_equal(got["tokens"][0, :len(cond)], cond) and got["mask"][0].sum() == len(cond)
    assert c["tokens"] == max(lengths) and len(set(lengths)) > 1   # instructions differ in length: variable n
    assert validate(out) == []
    assert main(["embed", str(frames_embedded), "-o", str(out), "--condition", f"vlm:{models[arch]}"]) == 0
    assert load_manifest(out) == m                       # done already: nothing to do
    assert main(["embed", str(frames_embedded), "--condition", f"vlm:{models[arch]}"]) == 2
    assert "pass -o OUT" in capsys.readouterr().err
    bad = out.parent / f"{arch}_bad"
    shutil.copytree(out, bad)

    def wide(ms):
        from dustdata.samples import encode_npy

        first = next(i for i, (n, _) in enumerate(ms) if n.endswith(".cond.npy"))
        ms[first] = (ms[first][0], encode_npy(np.zeros((3, 47), np.float16)))
        return ms

    shardtools.rewrite(bad, 0, wide)
    problems = validate(bad)
    assert len(problems) == 1 and "member cond.npy" in problems[0] and "expected [1.." in problems[0]


def test_a_raw_dataset_is_frame_embedded_first(models, tmp_path):
    raw = build(tmp_path / "raw", episodes=1, frames=6, embedder=None)
    assert main(["embed", str(raw), "-o", str(tmp_path / "out"), "--condition", f"vlm:{models['llava']}",
                 "--cameras", "side"]) == 0
    m = load_manifest(tmp_path / "out")
    assert m["embedder"]["cameras"] == ["side"] and m["condition"]["cameras"] == ["side"]
    assert not (tmp_path / "out.frames.tmp").exists() and validate(tmp_path / "out") == []


def test_the_loader_pads_the_stored_tokens_and_live_gives_the_same(models, frames_embedded, conditioned):
    data = conditioned["llava"]
    spec = MixtureSpec.from_config([{"path": str(data)}], vision_grid=4, condition="vlm")
    c = load_manifest(data)["condition"]
    assert spec.layout.vlm == (c["tokens"], 48) and spec.info()["D_c"] == 48 and spec.info()["N_c"] == c["tokens"]
    batch = next(iter(make_loader(spec, 4, num_workers=0, seed=0)))
    stored = members(data)
    assert batch["cond"].shape == (4, c["tokens"], 48) and batch["future"].shape == (4, 16, 64)
    for i, key in enumerate(batch["keys"]):
        cond = decode_npy(stored[key]["cond.npy"]).astype(np.float32)
        assert batch["cond_mask"][i].sum() == len(cond) and not batch["cond_mask"][i, len(cond):].any()
        assert np.array_equal(batch["cond"][i, :len(cond)].numpy(), cond) and not batch["cond"][i, len(cond):].any()
    live = MixtureSpec.from_config([{"path": str(data)}], vision_grid=4, condition="vlm_live",
                                   vlm=f"vlm:{models['llava']}")
    assert live.layout.vlm == spec.layout.vlm                          # counted from the instructions, no model pass
    assert match_key(live.vlm) == match_key(spec.vlm)
    got = next(iter(make_loader(live, 4, num_workers=0, seed=0)))
    assert got["keys"] == batch["keys"] and torch.equal(got["cond_mask"], batch["cond_mask"])
    assert torch.allclose(got["cond"], batch["cond"], atol=1e-3)
    assert torch.equal(got["future"], batch["future"])                 # the target is still the frame tower's
    with pytest.raises(LoaderError, match="no precomputed VLM condition"):
        MixtureSpec.from_config([{"path": str(frames_embedded)}], condition="vlm")
    with pytest.raises(LoaderError, match="differs from"):
        MixtureSpec.from_config([{"path": str(conditioned["llava"])}, {"path": str(conditioned["idefics3"])}],
                                condition="vlm")
    with pytest.raises(LoaderError, match="in that order"):
        MixtureSpec.from_config([{"path": str(data)}], condition="vlm", cameras=["wrist", "side"])
    with pytest.raises(LoaderError, match="needs vlm=DIR"):
        MixtureSpec.from_config([{"path": str(data)}], condition="vlm_live")


@pytest.fixture(scope="module")
def run(conditioned, tmp_path_factory):
    """`dustdata train` on the precomputed idefics3 condition: the tiny preset, 2 steps."""
    root = tmp_path_factory.mktemp("vlm_run")
    config = root / "train.toml"
    config.write_text(f'preset = "tiny"\nout = "{root / "run"}"\nsteps = 2\nbatch_size = 4\nnum_workers = 0\n'
                      f'vision_grid = 4\ncondition = "vlm"\n[[data]]\npath = "{conditioned["idefics3"]}"\n')
    assert main(["train", str(config)]) == 0
    return root / "run", conditioned["idefics3"]


def test_train_records_the_vlm_and_cond_dim_follows_its_width(run, models):
    from pipelines import checkpoint

    run_dir, data = run
    meta = checkpoint.load_meta(checkpoint.resolve(run_dir))
    assert meta["model_config"]["cond_dim"] == 48 and meta["layout"]["vlm"] == [load_manifest(data)["condition"]
                                                                                 ["tokens"], 48]
    assert meta["vlm"]["weights_sha256"] == load_vlm(f"vlm:{models['idefics3']}").weights_sha256
    assert meta["vlm"]["model"] == str(models["idefics3"].resolve())
    # the paper preset takes the width from the data too (Eagle's 2048 is only its default)
    cfg = load(base={"preset": "paper", "data": [{"path": str(data)}], "condition": "vlm"})
    from pipelines.train import mixture_spec

    info = mixture_spec(cfg).info()
    assert cfg.model_config(cond_dim=info["D_c"]).cond_dim == 48


def test_policy_builds_the_training_condition_live(run, models, tmp_path):
    run_dir, data = run
    policy = Policy.load(run_dir)
    assert policy.tower is None and policy.vlm.weights_sha256 == load_manifest(data)["condition"]["weights_sha256"]
    spec = MixtureSpec.from_config([{"path": str(data)}], vision_grid=4, condition="vlm")
    batch = next(iter(make_loader(spec, 2, num_workers=0, seed=0)))
    m = members(data)[batch["keys"][0]]
    images = {cam: decode_jpeg(m[f"{cam}.jpg"]) for cam in policy.cameras}
    cond, mask = policy.condition(images, m["instruction.txt"].decode())
    assert np.array_equal(mask, batch["cond_mask"][0].numpy())
    assert np.array_equal(cond, batch["cond"][0].numpy())
    a = policy.act(images, np.zeros(8, np.float32), "pick up the cube")
    assert a.shape == (16, 8) and np.isfinite(a).all()
    with pytest.raises(PolicyError, match="no image for camera 'wrist'"):
        policy.act({"side": images["side"]}, np.zeros(8, np.float32), "x")
    other = save_tiny_vlm(tmp_path / "other", "idefics3", seed=1)
    with pytest.raises(PolicyError, match="weights differ from the VLM the run's condition was made with"):
        Policy.load(run_dir, vlm=f"vlm:{other}")
    moved = tmp_path / "run"
    shutil.copytree(run_dir, moved)
    from pipelines import checkpoint

    meta_path = checkpoint.resolve(moved) / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["vlm"]["model"] = str(tmp_path / "gone")
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(PolicyError, match="not on this machine; pass vlm='vlm:DIR'"):
        Policy.load(moved)
    assert Policy.load(moved, vlm=f"vlm:{models['idefics3']}").vlm.layer == 2


def test_vlm_live_trains_and_its_policy_loads(models, frames_embedded, tmp_path):
    from pipelines.train import Trainer

    cfg = load(base={"out": str(tmp_path / "run"), "preset": "tiny", "steps": 1, "batch_size": 4, "num_workers": 0,
                     "vision_grid": 4, "condition": "vlm_live", "vlm": f"vlm:{models['llava']}",
                     "cameras": ["wrist"], "data": [{"path": str(frames_embedded)}]})
    Trainer(cfg).fit()
    policy = Policy.load(tmp_path / "run")
    assert policy.cameras == ["wrist"] and policy.layout.vlm[1] == 48
    assert policy.act({"wrist": frame(0)}, np.zeros(8, np.float32), "open the drawer").shape == (16, 8)
