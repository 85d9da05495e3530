"""`dustdata serve` under load: round-trip latency and throughput for 1, 2 and 4 loopback clients, requests
batched into one forward pass (--max-batch 8) against one at a time (--max-batch 1, as openpi serves).

  python bench/bench_serve.py [--run RUN] [--requests 24] [--clients 1,2,4]

Each setting starts a fresh `dustdata serve` subprocess on a free loopback port; every client (a thread
holding its own websocket, as one robot would) sends --requests DustBench observations (two 96x96 cameras,
state, instruction) back to back after a warm-up call. Without --run, a `small`-preset run is trained for
one step on two recorded DustBench demos (latency depends on the architecture, not on the weights).
Prints one JSON object: p50 / p99 round trip (ms) and requests/s per setting, and per client count the
ratio batched / one at a time.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from report import code_version, cpu_model, versions  # noqa: E402

CART = "dustbench_cartesian"


def small_run(root: Path) -> Path:
    from dustdata.cli import main
    from dustdata.sim.dustbench import cli
    from pipelines.config import load
    from pipelines.train import Trainer

    demos, raw, emb = root / "demos", root / "raw", root / "emb"
    assert cli.main(["record", "--out", str(demos), "--kind", "mcap", "--tasks", "press_button", "--embodiment", CART,
                     "--episodes", "2", "--seed", "0", "--workers", "1"]) == 0
    assert main(["convert", "mcap", str(demos), "--config", str(demos / "topic_map.yaml"), "-o", str(raw)]) == 0
    assert main(["stats", str(raw)]) == 0
    assert main(["embed", str(raw), "-o", str(emb)]) == 0
    cfg = load(base={"out": str(root / "run"), "preset": "small", "steps": 1, "batch_size": 4, "num_workers": 0,
                     "cameras": ["side", "wrist"], "data": [{"path": str(emb)}]})
    Trainer(cfg).fit()
    return root / "run"


def observations(n: int) -> list[dict]:
    from dustdata.sim.dustbench import make_env

    env = make_env("press_button", CART, seed=0, image_size=96)
    out = []
    for i in range(n):
        obs = env.reset(seed=i, render=True)
        out.append({"images": {c: obs["images"][c] for c in ("side", "wrist")}, "state": obs["state"],
                    "instruction": obs["instruction"]})
    return out


def serve(run: Path, max_batch: int, folder: Path) -> tuple[subprocess.Popen, int]:
    ready = folder / f"ready-{max_batch}.json"
    ready.unlink(missing_ok=True)
    proc = subprocess.Popen([sys.executable, "-m", "dustdata", "serve", str(run), "--port", "0", "--max-batch",
                             str(max_batch), "--ready-file", str(ready)], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not ready.exists():
        if proc.poll() is not None or time.time() > deadline:
            raise SystemExit(f"dustdata serve {run} did not start (exit {proc.poll()})")
        time.sleep(0.2)
    return proc, json.loads(ready.read_text())["port"]


def load_test(port: int, clients: int, requests: int, obs: list[dict]) -> dict:
    from pipelines.serve import RemotePolicy

    lat, errors = [[] for _ in range(clients)], []
    policies = [RemotePolicy(f"ws://127.0.0.1:{port}") for _ in range(clients)]
    for p in policies:   # warm-up: the first forward pass of a process is slower
        o = obs[0]
        p.act(o["images"], o["state"], o["instruction"])
    barrier = threading.Barrier(clients + 1)

    def client(i: int):
        p = policies[i]
        barrier.wait()
        for r in range(requests):
            o = obs[(i * requests + r) % len(obs)]
            t0 = time.perf_counter()
            try:
                p.act(o["images"], o["state"], o["instruction"])
            except Exception as exc:   # counted, never hidden
                errors.append(str(exc))
            lat[i].append((time.perf_counter() - t0) * 1e3)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    barrier.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    for p in policies:
        p.close()
    flat = np.concatenate([np.asarray(x) for x in lat])
    return {"clients": clients, "requests": int(flat.size), "errors": len(errors),
            "p50_ms": round(float(np.percentile(flat, 50)), 1), "p99_ms": round(float(np.percentile(flat, 99)), 1),
            "throughput_rps": round(flat.size / wall, 2)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, default=None)
    p.add_argument("--requests", type=int, default=24, help="requests per client (default %(default)s)")
    p.add_argument("--clients", default="1,2,4")
    args = p.parse_args()
    counts = [int(c) for c in args.clients.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run = args.run or small_run(tmp)
        obs = observations(8)
        rows = {}
        for max_batch in (1, 8):   # one server per setting, the client counts against it in turn
            proc, port = serve(run, max_batch, tmp)
            try:
                for c in counts:
                    rows[(max_batch, c)] = load_test(port, c, args.requests, obs)
            finally:
                proc.terminate()
                proc.wait(30)
    result = {"bench": "serve", "cpu": cpu_model(), "code": code_version(), "versions": versions(),
              "run": str(args.run) if args.run else "small preset, 1 training step (latency only)",
              "requests_per_client": args.requests,
              "one_at_a_time": [rows[(1, c)] for c in counts], "batched_max8": [rows[(8, c)] for c in counts],
              "ratio_batched_over_one_at_a_time": [
                  {"clients": c, "throughput": round(rows[(8, c)]["throughput_rps"] / rows[(1, c)]["throughput_rps"], 3),
                   "p50": round(rows[(8, c)]["p50_ms"] / rows[(1, c)]["p50_ms"], 3),
                   "p99": round(rows[(8, c)]["p99_ms"] / rows[(1, c)]["p99_ms"], 3)} for c in counts]}
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
