"""dustdata serve: openpi's websocket protocol on a loopback port, driven by the real openpi-client from its
own environment, by our RemotePolicy and by `dustdata eval --server`."""
from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
import websockets.sync.client

from dustdata.cli import main
from dustdata.sim.dustbench import cli, make_env
from pipelines.config import load
from pipelines.evaluate import EvalError, evaluate
from pipelines.policy import Policy
from pipelines.serve import PolicyServer, RemotePolicy, Served, WireError, load_served, packb, unpackb
from pipelines.train import Trainer

CART = "dustbench_cartesian"
REPO = Path(__file__).resolve().parents[1]
OPENPI_CLIENT = "openpi-client==0.1.2"
# the openpi-client environment is made once and kept (it cannot live in ours: it pins numpy < 2)
CACHE = Path(os.environ.get("DUST_TEST_CACHE", Path.home() / ".cache" / "dust-tests"))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("serve")
    demos, raw, emb = root / "demos", root / "raw", root / "emb"
    assert cli.main(["record", "--out", str(demos), "--kind", "mcap", "--tasks", "press_button", "--embodiment", CART,
                     "--episodes", "2", "--seed", "3", "--workers", "1"]) == 0
    assert main(["convert", "mcap", str(demos), "--config", str(demos / "topic_map.yaml"), "-o", str(raw)]) == 0
    assert main(["stats", str(raw)]) == 0
    assert main(["embed", str(raw), "-o", str(emb)]) == 0
    cfg = load(base={"out": str(root / "run"), "preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0,
                     "data": [{"path": str(emb)}]})
    Trainer(cfg).fit()
    return root / "run"


class Live:
    """A PolicyServer on a free loopback port, its event loop in a thread."""

    def __init__(self, served: Served, **kw):
        self.server = PolicyServer(served, "127.0.0.1", 0, **kw)
        self.thread = threading.Thread(target=lambda: asyncio.run(self.server.serve()), daemon=True)
        self.thread.start()
        assert self.server.ready.wait(30)
        self.url = f"ws://127.0.0.1:{self.server.port}"

    def stop(self):
        self.server.close()
        self.thread.join(10)


@pytest.fixture(scope="module")
def served(run):
    return load_served(str(run))


@pytest.fixture
def live(served):
    srv = Live(served, max_message_mb=0.1)
    yield srv
    srv.stop()


def observation(seed: int = 0) -> dict:
    env = make_env("press_button", CART, seed=seed, image_size=96)
    obs = env.reset(seed=seed, render=True)
    return {"images": {c: obs["images"][c] for c in ("side", "wrist")}, "state": obs["state"],
            "prompt": obs["instruction"]}


def raw_call(ws, payload):
    ws.send(payload)
    reply = ws.recv(timeout=60)
    return reply if isinstance(reply, str) else unpackb(reply)


def test_the_wire_is_openpi_msgpack_numpy():
    arrays = {"f": np.arange(6, dtype=np.float32).reshape(2, 3), "u": np.zeros((2, 2, 3), np.uint8),
              "b": np.array([True, False]), "i": np.int64(7), "nested": [{"x": np.float64(0.5)}]}
    plain = msgpack.unpackb(packb(arrays))   # what any msgpack reader sees: openpi's ndarray maps
    assert plain["f"] == {b"__ndarray__": True, b"data": arrays["f"].tobytes(), b"dtype": "<f4", b"shape": [2, 3]}
    assert plain["i"] == {b"__npgeneric__": True, b"data": 7, b"dtype": "<i8"}
    back = unpackb(packb(arrays))
    for key in ("f", "u", "b"):
        assert back[key].dtype == arrays[key].dtype and np.array_equal(back[key], arrays[key])
    assert back["i"] == 7 and back["nested"][0]["x"] == 0.5
    with pytest.raises(ValueError, match="unsupported dtype"):
        packb({"o": np.array([object()], dtype=object)})
    for dtype in ("|O", "|V8", "<c16"):   # written by hand on purpose: a sender that is not openpi-client
        evil = msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 16, b"dtype": dtype, b"shape": [1]})
        with pytest.raises(WireError, match="refused"):
            unpackb(evil)
    short = msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 3, b"dtype": "<f4", b"shape": [2]})
    with pytest.raises(WireError, match="needs 8 bytes, got 3"):
        unpackb(short)
    with pytest.raises(WireError, match="malformed msgpack"):
        unpackb(b"\xc1\xff\x00")


def openpi_python() -> Path:
    """A virtual environment holding the real openpi-client (made once, kept under DUST_TEST_CACHE)."""
    venv = CACHE / "openpi-client-0.1.2"
    py = venv / "bin" / "python"
    if not (venv / ".ok").exists():
        subprocess.run([sys.executable, "-m", "venv", "--clear", str(venv)], check=True)
        # openpi-client 0.1.2 imports typing_extensions without declaring it
        subprocess.run([str(py), "-m", "pip", "install", "-q", OPENPI_CLIENT, "typing_extensions"], check=True)
        (venv / ".ok").write_text(OPENPI_CLIENT + "\n")
    return py


ROBOT_SIDE = r'''
import json, sys
import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy
port, key, obs_path = int(sys.argv[1]), sys.argv[2], sys.argv[3]
data = np.load(obs_path)
obs = {"images": {"side": data["side"], "wrist": data["wrist"]}, "state": data["state"], "prompt": str(data["prompt"])}
policy = WebsocketClientPolicy("127.0.0.1", port, api_key=key)
meta = policy.get_server_metadata()
out = policy.infer(obs)
try:
    policy.infer({**obs, "state": data["state"][:2]})
    err = None
except RuntimeError as exc:
    err = str(exc)
again = policy.infer(obs)   # the connection is still usable after the error
np.save(obs_path + ".actions.npy", np.stack([out["actions"], again["actions"]]))
print(json.dumps({"chunk": meta["chunk"], "embodiments": list(meta["embodiments"]), "names":
                  meta["embodiments"]["dustbench_cartesian"]["action_names"], "dtype": str(out["actions"].dtype),
                  "shape": list(out["actions"].shape), "timing": sorted(out["server_timing"]), "error": err,
                  "numpy": np.__version__}))
'''


def test_the_real_openpi_client_drives_the_server(served, run, tmp_path):
    py = openpi_python()
    srv = Live(served, api_key="s3cret")
    try:
        obs = observation(5)
        path = tmp_path / "obs.npz"
        np.savez(path, side=obs["images"]["side"], wrist=obs["images"]["wrist"], state=obs["state"],
                 prompt=obs["prompt"])
        script = tmp_path / "robot.py"
        script.write_text(ROBOT_SIDE)
        got = subprocess.run([str(py), str(script), str(srv.server.port), "s3cret", str(path)], capture_output=True,
                             text=True, timeout=120)
        assert got.returncode == 0, got.stderr
        out = json.loads(got.stdout.strip().splitlines()[-1])
        assert out["numpy"].startswith("1.")   # really the client's own environment
        assert out["chunk"] == 8 and out["embodiments"] == [CART] and out["names"] == ["x", "y", "z", "gripper_close"]
        assert out["dtype"] == "float32" and out["shape"] == [8, 4] and out["timing"] == ["infer_ms"]
        assert "state: expected 4 values" in out["error"]
        actions = np.load(str(path) + ".actions.npy")
        policy = Policy.load(run)   # a fresh connection acts as a freshly loaded Policy (seed 0), in robot units
        first = policy.act(obs["images"], obs["state"], obs["prompt"])
        np.testing.assert_array_equal(actions[0], first)
        np.testing.assert_array_equal(actions[1], policy.act(obs["images"], obs["state"], obs["prompt"]))
        # a wrong key is refused at the handshake, before any model work
        requests = srv.server.stats["requests"]
        bad = subprocess.run([str(py), str(script), str(srv.server.port), "wrong", str(path)], capture_output=True,
                             text=True, timeout=120)
        assert bad.returncode != 0 and "401" in bad.stderr
        assert srv.server.stats["requests"] == requests
    finally:
        srv.stop()


def test_bad_requests_get_one_line_errors_and_the_connection_stays_usable(live):
    obs = observation(1)
    good = packb(obs)
    cases = [
        (b"\x93\x01", "malformed msgpack"),
        ("hello", "expected a binary msgpack message"),
        (packb([1, 2]), "observation: expected a map"),
        (packb({**obs, "images": {"side": obs["images"]["side"]}}), "images: missing camera 'wrist'"),
        (packb({**obs, "images": {**obs["images"], "side": np.zeros((8, 8, 3), np.float32)}}),
         "images/side: expected uint8 [H, W, 3], got float32"),
        (packb({**obs, "images": {**obs["images"], "wrist": obs["images"]["wrist"][..., 0]}}),
         "images/wrist: expected uint8 [H, W, 3], got uint8 [96, 96]"),
        (packb({**obs, "images": {**obs["images"], "side": np.zeros((3, 96, 96), np.uint8)}}), "(channels last)"),
        (packb({**obs, "state": obs["state"][:3]}), "state: expected 4 values (x, y, z, gripper_closure)"),
        (packb({**obs, "state": np.array([0.4, np.nan, 0.1, np.inf])}), "state: 2 value(s) are NaN or inf"),
        (packb({**obs, "state": None}), "state: missing"),
        (packb({**obs, "prompt": 3}), "prompt: expected the instruction as a string"),
        (packb({**obs, "embodiment": "franka_fr3_joint"}), "embodiment: 'franka_fr3_joint' is not one this run acts for"),
        (msgpack.packb({"state": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}}),
         "array dtype object is refused"),
        (packb({**obs, "images": {**obs["images"], "side": np.zeros((240, 320, 3), np.uint8)}}),
         "over the limit of 104857 bytes (--max-message-mb)"),
        (packb({"__ctrl__": "reset", "seed": "x"}), "seed: expected an int"),
    ]
    with websockets.sync.client.connect(live.url, max_size=None) as ws:
        unpackb(ws.recv(timeout=30))   # the metadata
        for payload, message in cases:
            reply = raw_call(ws, payload)
            assert isinstance(reply, str) and message in reply and "\n" not in reply, (message, reply)
            ok = raw_call(ws, good)
            assert ok["actions"].shape == (8, 4) and np.isfinite(ok["actions"]).all()
    urllib.request.urlopen(f"http://127.0.0.1:{live.server.port}/healthz", timeout=10).close()   # 200


def test_a_client_leaving_mid_request_does_not_disturb_the_others(live):
    obs = packb(observation(2))
    with websockets.sync.client.connect(live.url, max_size=None) as ws:
        ws.recv(timeout=30)
        ws.send(obs)
        ws.close()   # gone before its reply
    with websockets.sync.client.connect(live.url, max_size=None) as other:
        other.recv(timeout=30)
        for _ in range(3):
            assert raw_call(other, obs)["actions"].shape == (8, 4)
    with urllib.request.urlopen(f"http://127.0.0.1:{live.server.port}/healthz", timeout=10) as r:
        assert r.status == 200


def test_requests_that_arrive_together_share_a_forward_pass_and_keep_their_own_noise(served, run):
    """The first forward pass is held until three more clients are queued; they are then served as one
    batch, and each gets exactly what its own in-process Policy (reset to the same seed) gets."""
    real, srv = served.infer, None
    held = threading.Event()

    def infer(requests):
        if not held.is_set():
            deadline = time.time() + 30
            while srv.server.queue.qsize() < 3 and time.time() < deadline:
                time.sleep(0.01)
            held.set()
        return real(requests)

    served.infer = infer
    try:
        srv = Live(served, max_batch=8)
        obs = [observation(s) for s in range(4)]
        results = {}

        def one(i):
            p = RemotePolicy(srv.url)
            p.reset(100 + i)
            results[i] = p.act(obs[i]["images"], obs[i]["state"], obs[i]["prompt"], embodiment=CART)
            p.close()

        threads = [threading.Thread(target=one, args=(i,)) for i in range(4)]
        threads[0].start()
        time.sleep(0.5)
        for t in threads[1:]:
            t.start()
        for t in threads:
            t.join(60)
        assert srv.server.stats["largest_batch"] == 3 and srv.server.stats["batches"] == 2
        policy = Policy.load(run)
        for i in range(4):
            policy.reset(100 + i)
            np.testing.assert_allclose(results[i], policy.act(obs[i]["images"], obs[i]["state"], obs[i]["prompt"]),
                                       atol=1e-5)
    finally:
        served.infer = real
        if srv is not None:
            srv.stop()


def test_eval_through_the_server_equals_in_process(run, live, tmp_path):
    kw = dict(tasks=["press_button"], embodiment=CART, episodes=2, seeds=(0,), workers=1)
    here = evaluate(run, out=tmp_path / "here", **kw)
    there = evaluate(run, out=tmp_path / "there", server=live.url, **kw)
    strip = ("latency_ms", "nfe")
    rows = [[{k: v for k, v in r.items() if k not in strip} for r in rep["settings"][0]["episodes"]]
            for rep in (here, there)]
    assert rows[0] == rows[1] and there["policy"]["server"] == live.url
    # the same chunks, call by call, as the in-process policy under the same seeds
    remote, policy = RemotePolicy(live.url), Policy.load(run)
    obs = observation(7)
    for seed in (0, 9):
        remote.reset(seed)
        policy.reset(seed)
        for _ in range(2):
            np.testing.assert_array_equal(remote.act(obs["images"], obs["state"], obs["prompt"], embodiment=CART),
                                          policy.act(obs["images"], obs["state"], obs["prompt"]))
    with pytest.raises(ValueError, match="the server samples joint with N_A = 4"):
        remote.act(obs["images"], obs["state"], obs["prompt"], steps=8)
    remote.close()
    with pytest.raises(EvalError, match="expected ws://HOST:PORT"):
        evaluate(run, out=tmp_path / "x", server="127.0.0.1:1", **kw)
    with pytest.raises(EvalError, match="cannot connect"):
        evaluate(run, out=tmp_path / "x", server="ws://127.0.0.1:1", **kw)


def test_a_guided_server_equals_guided_evaluation_in_process(run, tmp_path):
    from pipelines.policy import PolicyError

    with pytest.raises(PolicyError, match="instruction_dropout = 0"):   # the plain run never learned without it
        load_served(str(run), guidance=2.0)
    cfg = load(base={"out": str(tmp_path / "cfg"), "preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0,
                     "data": [{"path": str(run.parent / "emb")}], "instruction_dropout": 0.3})
    Trainer(cfg).fit()
    srv = Live(load_served(str(tmp_path / "cfg"), guidance=2.0))
    try:
        kw = dict(tasks=["press_button"], embodiment=CART, episodes=1, seeds=(0,), workers=1, guidance=2.0)
        here = evaluate(tmp_path / "cfg", out=tmp_path / "here", **kw)
        there = evaluate(tmp_path / "cfg", out=tmp_path / "there", server=srv.url, **kw)
        assert [r["success"] for r in here["settings"][0]["episodes"]] == \
            [r["success"] for r in there["settings"][0]["episodes"]]
        assert here["settings"][0]["mean_nfe"] == 8 and there["config"]["guidance"] == 2.0
        with pytest.raises(EvalError, match="samples with guidance 2"):
            evaluate(tmp_path / "cfg", out=tmp_path / "x", server=srv.url, **{**kw, "guidance": 1.0})
    finally:
        srv.stop()


def test_the_cli_serves_until_stopped_and_refuses_clearly(run, tmp_path):
    ready = tmp_path / "ready.json"
    proc = subprocess.Popen([sys.executable, "-m", "dustdata", "serve", str(run), "--port", "0", "--ready-file",
                             str(ready), "--api-key", "k"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.time() + 120
        while not ready.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.2)
        port = json.loads(ready.read_text())["port"]
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as r:
            assert r.status == 200
        with pytest.raises(ConnectionError, match="cannot connect"):
            RemotePolicy(f"ws://127.0.0.1:{port}", api_key="nope")
        p = RemotePolicy(f"ws://127.0.0.1:{port}", api_key="k")
        obs = observation(3)
        assert p.act(obs["images"], obs["state"], obs["prompt"]).shape == (8, 4)
        p.close()
    finally:
        proc.terminate()
        proc.wait(30)
    got = subprocess.run([sys.executable, "-m", "dustdata", "serve", str(tmp_path / "nope")], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert got.returncode == 2 and got.stderr.strip().startswith("dustdata serve: error:")
    assert len(got.stderr.strip().splitlines()) == 1
