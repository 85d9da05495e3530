"""Rerun recordings: `inspect --rerun` and `eval --rerun` write what the dataset / the rollouts hold, read back
with rerun's own reader (rerun.chunk.RrdReader); bad outputs and selections are one line, exit 2."""
from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from dustdata.cli import main
from dustdata.embodiment import Embodiment
from dustdata.inspect import inspect
from dustdata.samples import decode_npy
from dustdata.shards.manifest import load_manifest, read_episodes
from dustdata.shards.rewrite import read_samples

CART = "dustbench_cartesian"


def path(*parts) -> str:
    return "/" + "/".join(rr.escape_entity_path_part(str(p)) for p in parts)


def contents(rrd) -> dict[str, dict]:
    """{entity path: {"rows", "static", "timelines", "frames", "time_ns", "values"}} of the file's recording."""
    out: dict[str, dict] = {}
    for chunk in RrdReader(rrd).stream():
        e = out.setdefault(chunk.entity_path, {"rows": 0, "static": 0, "timelines": set(), "columns": {}, "_rows": []})
        batch = chunk.to_record_batch()
        if chunk.is_static:
            e["static"] += chunk.num_rows
            for name in batch.schema.names:
                e["columns"][name] = batch.column(name).to_pylist()
            continue
        e["rows"] += chunk.num_rows
        e["timelines"] |= set(chunk.timeline_names)
        data = {n: batch.column(n) for n in batch.schema.names if ":" in n}
        frames = batch.column("frame").to_pylist()
        time_ns = batch.column("time").cast(pa.int64()).to_pylist()
        for i in range(chunk.num_rows):
            e["_rows"].append((frames[i], time_ns[i], {n: c[i].as_py() for n, c in data.items()}))
    for e in out.values():
        e["_rows"].sort(key=lambda r: r[0])
        e["frames"] = [r[0] for r in e["_rows"]]
        e["time_ns"] = [r[1] for r in e["_rows"]]
        e["values"] = {n: [r[2][n] for r in e["_rows"]] for n in (e["_rows"][0][2] if e["_rows"] else {})}
    return out


def episodes_in(c: dict) -> list[str]:
    return sorted({p.split("/")[2] for p in c if p.startswith("/episode/")})


def scalars(entry: dict) -> np.ndarray:
    return np.array([v[0] if len(v) == 1 else v for v in entry["values"]["Scalars:scalars"]])


def episode_members(root, row) -> list[tuple[dict, dict]]:
    samples = read_samples(root / row["shard"], lambda key, suffix: key.startswith(row["uid"] + "_"))
    return sorted(((json.loads(m["meta.json"]), m) for _, m in samples), key=lambda p: p[0]["t"])


def one_line_error(capsys, prefix: str, message: str) -> None:
    err = capsys.readouterr().err
    assert err.startswith(prefix) and message in err and err.count("\n") == 1, err


# -- fixtures: DustBench demos recorded as MCAP, converted (with a sync report), embedded; a tiny run on them

@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    from dustdata.sim.dustbench import cli
    from pipelines.config import load
    from pipelines.train import Trainer

    root = tmp_path_factory.mktemp("rerun")
    demos, raw, emb = root / "demos", root / "raw", root / "emb"
    assert cli.main(["record", "--out", str(demos), "--kind", "mcap", "--tasks", "press_button",
                     "--embodiment", CART, "--episodes", "1", "--seed", "4", "--workers", "1"]) == 0
    assert main(["convert", "mcap", str(demos), "--config", str(demos / "topic_map.yaml"), "-o", str(raw)]) == 0
    assert main(["stats", str(raw)]) == 0
    assert main(["embed", str(raw), "-o", str(emb)]) == 0
    cfg = load(base={"out": str(root / "run"), "preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0,
                     "vision_grid": 4, "data": [{"path": str(emb)}]})
    Trainer(cfg).fit()
    return raw, root / "run"


# -- inspect --rerun ------------------------------------------------------------------------

def test_inspect_records_the_chosen_episodes_on_their_own_timelines(make_dataset, tmp_path, capsys):
    ds = make_dataset(episodes=3, frames=12, size=(48, 64), max_shard_samples=24)
    manifest, rows = load_manifest(ds), read_episodes(ds)
    rrd = tmp_path / "episodes.rrd"
    assert main(["inspect", str(ds), "--rerun", str(rrd), "--episodes", f"2,{rows[0]['uid']}"]) == 0
    assert f"open it with: rerun {rrd}" in capsys.readouterr().out
    c = contents(rrd)
    assert episodes_in(c) == sorted([rows[0]["uid"], rows[2]["uid"]])     # an index and a uid; not episode 1
    assert RrdReader(rrd).blueprints(), "no viewer layout in the file"
    assert not list(tmp_path.glob(".*")), "a temporary file was left behind"
    emb = Embodiment(manifest["embodiments"]["franka_fr3_joint"])
    for row in (rows[0], rows[2]):
        uid, samples = row["uid"], episode_members(ds, row)
        assert len(samples) == row["frames"] == 12
        ts = np.array([meta["timestamp_ns"] for meta, _ in samples])
        for cam in manifest["cameras"]:
            e = c[path("episode", uid, "camera", cam)]
            assert e["rows"] == 12 and e["timelines"] == {"time", "frame"}
            assert e["frames"] == list(range(12)) and e["time_ns"] == list(ts - ts[0])
            assert bytes(e["values"]["EncodedImage:blob"][5][0]) == samples[5][1][f"{cam}.jpg"]   # the JPEG as stored
        state = np.stack([decode_npy(m["state.npy"]) for _, m in samples])
        action = np.stack([decode_npy(m["action.npy"])[0] for _, m in samples])
        for which, values in (("state", state), ("action", action)):
            for i, name in enumerate(emb.dim_names(which)):
                e = c[path("episode", uid, which, name)]
                assert e["rows"] == 12 and e["time_ns"] == list(ts - ts[0])
                np.testing.assert_allclose(scalars(e), values[:, i], rtol=1e-6)
                assert e["columns"]["SeriesLines:names"] == [[name]]
        log = c[path("episode", uid, "instruction")]
        assert log["frames"] == [0] and log["values"]["TextLog:text"] == [[row["instruction"]]]
        assert c[path("episode", uid, "info")]["static"] == 1
    # no --episodes: the first episode only; --json says what was written
    assert inspect(ds, as_json=True, rerun=tmp_path / "first.rrd") == 0
    summary = json.loads(capsys.readouterr().out)
    assert [e["uid"] for e in summary["rerun"]["episodes"]] == [rows[0]["uid"]]
    assert episodes_in(contents(tmp_path / "first.rrd")) == [rows[0]["uid"]]


def test_inspect_records_the_sync_skew_of_every_stream(bench, tmp_path, capsys):
    raw, _ = bench
    rrd = tmp_path / "mcap.rrd"
    assert main(["inspect", str(raw), "--rerun", str(rrd), "--episodes", "all"]) == 0
    manifest, (row,) = load_manifest(raw), read_episodes(raw)
    c = contents(rrd)
    report = manifest["sync"][row["uid"]]
    assert len(report["streams"]) >= 4      # cameras, joint states, gripper, commands
    for stream, s in report["streams"].items():
        e = c[path("episode", row["uid"], "sync", stream)]
        assert e["frames"] == [0, row["frames"] - 1]
        sk = s["skew_ms"]
        assert e["values"]["Scalars:scalars"] == [[sk["p50"], sk["p95"], sk["max"]]] * 2
    for name in Embodiment(manifest["embodiments"][CART]).dim_names("state"):
        assert c[path("episode", row["uid"], "state", name)]["rows"] == row["frames"]
    info = c[path("episode", row["uid"], "info")]["columns"]["TextDocument:text"][0][0]
    assert "## sync report" in info and "camera:side" in info


@pytest.mark.parametrize("args, message", [
    (["--rerun", "{rrd}", "--episodes", "5"], "--episodes 5: out of range: the dataset has 3 episodes (0-2)"),
    (["--rerun", "{rrd}", "--episodes", "1-9"], "--episodes 1-9: out of range"),
    (["--rerun", "{rrd}", "--episodes", "2-1"], "--episodes 2-1: an empty range"),
    (["--rerun", "{rrd}", "--episodes", "nope"], "--episodes nope: no episode with this uid"),
    (["--rerun", "{tmp}/missing/out.rrd"], "cannot write the recording: {tmp}/missing: no such folder"),
    (["--rerun", "{tmp}/afile/out.rrd"], "cannot write the recording: {tmp}/afile: is not a folder"),
    (["--rerun", "{tmp}/out.png"], "out.png: a rerun recording is named *.rrd"),
    (["--episodes", "0"], "--episodes picks the episodes of the rerun recording: pass --rerun OUT.rrd too"),
])
def test_inspect_refusals_are_one_line(args, message, make_dataset, tmp_path, capsys):
    ds = make_dataset(episodes=3, frames=4, size=(16, 16))
    (tmp_path / "afile").write_text("")
    fill = {"tmp": tmp_path, "rrd": tmp_path / "out.rrd"}
    assert main(["inspect", str(ds), *(a.format(**fill) for a in args)]) == 2
    one_line_error(capsys, "dustdata: error: ", message.format(**fill))
    assert not list(tmp_path.rglob("*.rrd")) and not list(tmp_path.glob(".*"))


# -- eval --rerun ---------------------------------------------------------------------------

def test_eval_records_frames_actions_plans_and_success_of_a_trained_run(bench, tmp_path, capsys):
    from pipelines.evaluate import main as eval_main
    from pipelines.policy import Policy

    _, run = bench
    rrd, out = tmp_path / "rollouts.rrd", tmp_path / "eval"
    assert eval_main([str(run), "--tasks", "press_button", "--embodiment", CART, "--episodes", "2", "--out", str(out),
                      "--exec-horizon", "4", "--rerun", str(rrd), "--rerun-episodes", "1"]) == 0
    assert f"open it with: rerun {rrd}" in capsys.readouterr().out
    report = json.loads((out / "results.json").read_text())
    first = report["settings"][0]["episodes"][0]
    assert "rerun" not in first and report["rerun"]["path"] == str(rrd)
    name = f"joint-q1_press_button_{first['seed']}"
    c = contents(rrd)
    assert episodes_in(c) == [name]                                   # the first rollout only
    emb, k = Embodiment.resolve(CART), Policy.load(run).chunk
    steps, calls = first["steps"], first["act_calls"]
    for cam in ("side", "wrist"):
        e = c[path("episode", name, "camera", cam)]
        assert e["rows"] == steps + 1 and e["frames"] == list(range(steps + 1))   # the reset frame, then each step
        assert e["time_ns"][10] == 10 * 100_000_000                              # 10 Hz control
    for dim in emb.dim_names("state"):
        assert c[path("episode", name, "state", dim)]["rows"] == steps + 1
    for dim in emb.dim_names("action"):
        assert c[path("episode", name, "action", dim)]["frames"] == list(range(steps))
        plans = sorted(p for p in c if p.startswith(path("episode", name, "plan", dim) + "/"))
        assert len(plans) == calls
        for call, p in enumerate(plans):     # each chunk on the steps it covers, from its re-plan on
            assert c[p]["frames"] == list(range(4 * call, 4 * call + k))
    # the executed action is the first H rows of each planned chunk
    x = emb.dim_names("action")[0]
    executed = scalars(c[path("episode", name, "action", x)])
    plan0 = scalars(c[sorted(p for p in c if p.startswith(path("episode", name, "plan", x) + "/"))[0]])
    np.testing.assert_allclose(executed[:4], plan0[:4], rtol=1e-6)
    success = c[path("episode", name, "success")]
    assert success["frames"] == [steps] and scalars(success).tolist() == [float(first["success"])]
    outcome = c[path("episode", name, "outcome")]["values"]["TextLog:text"][0][0]
    assert outcome.startswith("success" if first["success"] else "failure")


def test_eval_recording_with_workers_keeps_the_episode_order(tmp_path):
    from pipelines.evaluate import evaluate

    rrd = tmp_path / "expert.rrd"
    report = evaluate("expert", tasks=["press_button", "open_drawer"], episodes=2, workers=2, out=tmp_path / "eval",
                      rerun=rrd, rerun_episodes=3)
    records = report["settings"][0]["episodes"]
    names = [f"joint-q1_{r['task']}_{r['seed']}" for r in records[:3]]
    assert [e["name"] for e in report["rerun"]["episodes"]] == names
    c = contents(rrd)
    assert episodes_in(c) == sorted(names)
    for r, name in zip(records, names):
        assert c[path("episode", name, "camera", "side")]["rows"] == r["steps"] + 1
        assert c[path("episode", name, "action", "x")]["rows"] == r["steps"]
        assert scalars(c[path("episode", name, "success")]).tolist() == [1.0]
        assert not any("/plan/" in p for p in c)     # the expert's chunk of one is the executed action


@pytest.mark.parametrize("args, message", [
    (["--rerun", "{tmp}/missing/out.rrd"], "cannot write the recording: {tmp}/missing: no such folder"),
    (["--rerun", "{tmp}/out.rrd", "--rerun-episodes", "0"], "rerun episodes must be >= 1, got 0"),
])
def test_eval_refusals_are_one_line_before_any_rollout(args, message, tmp_path, capsys):
    from pipelines.evaluate import main as eval_main

    argv = ["expert", "--tasks", "press_button", "--episodes", "1", "--out", str(tmp_path / "eval")]
    assert eval_main(argv + [a.format(tmp=tmp_path) for a in args]) == 2
    one_line_error(capsys, "dustdata eval: error: ", message.format(tmp=tmp_path))
    assert not (tmp_path / "eval" / "results.json").exists() and not list(tmp_path.rglob("*.rrd"))
