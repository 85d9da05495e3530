"""dustdata serve: a trained run behind openpi's websocket policy protocol.

  dustdata serve RUN [--host 127.0.0.1] [--port 8000] [--device cpu|cuda] [--n-a 4] [--q 1] [--max-batch 8]

A robot's control loop (another process, machine or Python environment) drives the run with the
`openpi-client` package and no code of ours:

  from openpi_client.websocket_client_policy import WebsocketClientPolicy
  policy = WebsocketClientPolicy("127.0.0.1", 8000)      # gets the metadata message
  actions = policy.infer({"images": {"side": rgb, "wrist": rgb2}, "state": q,
                          "prompt": "put the red cube in the bowl"})["actions"]   # [k, d_a]

The wire protocol is openpi's: on connect the server sends one metadata message (the run's
embodiments with their cameras, image sizes, state and action names, the chunk k, the control
rate and how the instruction is read); then every binary message is an observation and gets one
reply {"actions": float32 [k, d_a] in the embodiment's units, "server_timing": {"infer_ms": ..}}.
Messages are msgpack with numpy arrays as openpi_client.msgpack_numpy writes them (maps with
b"__ndarray__", b"data", b"dtype", b"shape"); object, void and complex dtypes are refused.

An observation: `images` {camera: uint8 [H, W, 3]} (resized on the server to the size the run was
trained on, said once in the log), `state` [d_s] in the embodiment's units, `prompt` (the
instruction), `embodiment` (a registered name; optional when the run acts for one). A run
conditioned on privileged scene tokens reads `scene` [N, D] instead of images and prompt.
A bad observation gets a one-line text reply naming the key and what was expected (as openpi's
server replies to errors with text); the connection stays open and other clients go on.

Control messages (maps with "__ctrl__"): "reset" (optional "seed") re-seeds this connection's
sampling noise, as Policy.reset does in-process; openpi's "episode_start" / "episode_end" are
acknowledged. A connection starts as a fresh Policy does (seed 0).

Requests that arrive while the model is busy are served together in one forward pass, up to
--max-batch (1 serves one at a time, as openpi does); each request keeps its own connection's noise,
so its actions do not depend on what it was batched with. GET /healthz answers 200 while the model
is loaded. --api-key checks openpi-client's `Authorization: Api-Key KEY` header before the
websocket opens. Binds 127.0.0.1 unless --host says otherwise.
"""
from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import http
import json
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

log = logging.getLogger("dustdata.serve")

DEFAULT_MAX_MESSAGE_MB = 32.0


class WireError(ValueError):
    """A message that is not openpi-msgpack; the text says where."""


class RequestError(ValueError):
    """An observation the run cannot act on; one line naming the key and what was expected."""


# ----------------------------------------------------------------------------------------- wire

def _pack_array(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _dtype(spec) -> np.dtype:
    try:
        dt = np.dtype(spec.decode() if isinstance(spec, bytes) else spec)
    except (TypeError, ValueError, UnicodeDecodeError):
        raise WireError(f"array dtype {spec!r} is not a numpy dtype") from None
    if dt.kind in ("V", "O", "c") or dt.hasobject:
        raise WireError(f"array dtype {dt} is refused (object, void and complex arrays are not decoded)")
    return dt


def _unpack_array(obj: dict):
    if b"__ndarray__" in obj:
        dt, data, shape = _dtype(obj.get(b"dtype")), obj.get(b"data"), obj.get(b"shape")
        if not isinstance(data, bytes) or not isinstance(shape, (list, tuple)) \
                or not all(isinstance(n, int) and n >= 0 for n in shape):
            raise WireError("an __ndarray__ map needs bytes `data` and a list of non-negative int `shape`")
        if len(data) != dt.itemsize * math.prod(shape):
            raise WireError(f"array of {dt} {list(shape)} needs {dt.itemsize * math.prod(shape)} bytes, got {len(data)}")
        return np.ndarray(buffer=data, dtype=dt, shape=tuple(shape))
    if b"__npgeneric__" in obj:
        return _dtype(obj.get(b"dtype")).type(obj.get(b"data"))
    return obj


def packb(obj) -> bytes:
    """openpi_client.msgpack_numpy.packb."""
    return msgpack.packb(obj, default=_pack_array)


def unpackb(data: bytes):
    """openpi_client.msgpack_numpy.unpackb, refusing object/void dtypes; WireError on anything malformed."""
    try:
        return msgpack.unpackb(data, object_hook=_unpack_array)
    except WireError:
        raise
    except Exception as exc:   # msgpack raises several unrelated types for malformed input
        raise WireError(f"malformed msgpack ({type(exc).__name__}: {exc})") from None


# ------------------------------------------------------------------------------------- requests

@dataclass
class Request:
    obs: dict                  # validated: images, state, prompt, embodiment, scene
    generator: object          # the connection's torch.Generator
    future: asyncio.Future


class Served:
    """The run's policy, what it expects of an observation, and the batched forward pass."""

    def __init__(self, policy, run: str, n_a: int = 4, q: int = 1, image_sizes: dict | None = None,
                 guidance: float = 1.0):
        from dustdata.embodiment import Embodiment

        self.policy, self.run, self.n_a, self.q, self.guidance = policy, run, n_a, q, guidance
        self.image_sizes = image_sizes or {}
        self.specs = {}
        for name, info in policy.info.items():
            try:
                emb = Embodiment.resolve(name)
                state_names, action_names = emb.dim_names("state"), emb.dim_names("action")
                cams, rate = [c for c in emb.cameras if c in policy.cameras], emb.rate_hz
            except Exception:   # not in this machine's registry: the run's own dims only
                state_names = [f"state_{i}" for i in range(info["state_dim"])]
                action_names = [f"action_{i}" for i in range(info["action_dim"])]
                cams, rate = list(policy.cameras), None
            self.specs[name] = {"state_dim": info["state_dim"], "action_dim": info["action_dim"],
                                "state_names": state_names, "action_names": action_names,
                                "cameras": [] if policy.privileged else cams, "rate_hz": rate,
                                "image_size": {c: self.image_sizes.get(c) for c in cams}}
        self.resized: set = set()

    def metadata(self, max_batch: int, max_message: int) -> dict:
        from dustdata import __version__

        meta = self.policy.meta
        return {"server": "dustdata serve", "version": __version__, "protocol": "openpi websocket, msgpack-numpy",
                "run": self.run, "checkpoint": Path(meta["checkpoint"]).name, "step": meta.get("step"),
                "model": meta["model"], "weights": "ema" if self.policy.ema else "raw",
                "embodiments": self.specs, "cameras": list(self.policy.cameras), "chunk": self.policy.chunk,
                "n_a": self.n_a, "q": self.q, "guidance": self.guidance, "privileged": self.policy.privileged,
                "scene_shape": list(self.policy.layout.scene) if self.policy.privileged else None,
                "instruction": ("none: the run reads ground-truth scene tokens (obs['scene'])" if self.policy.privileged
                                else "obs['prompt'], a string, embedded on the server by the run's text model"),
                "observation": {"images": "{camera: uint8 [H, W, 3]}", "state": "float [state_dim], robot units",
                                "prompt": "str", "embodiment": "str (optional when the run has one embodiment)"},
                "reply": {"actions": "float32 [chunk, action_dim], robot units", "server_timing": {"infer_ms": "float"}},
                "max_batch": max_batch, "max_message_bytes": max_message}

    def validate(self, obs) -> dict:
        """The observation's fields checked (cheap; on the event loop); RequestError names the first problem."""
        if not isinstance(obs, dict):
            raise RequestError(f"observation: expected a map, got {type(obs).__name__}")
        name = obs.get("embodiment")
        if name is None:
            if len(self.specs) != 1:
                raise RequestError(f"embodiment: missing; the run acts for several ({', '.join(self.specs)})")
            name = next(iter(self.specs))
        if not isinstance(name, str) or name not in self.specs:
            raise RequestError(f"embodiment: {name!r} is not one this run acts for ({', '.join(self.specs)})")
        spec = self.specs[name]
        state = obs.get("state")
        if state is None:
            raise RequestError(f"state: missing; expected {spec['state_dim']} values ({', '.join(spec['state_names'])})")
        state = np.asarray(state)
        if state.dtype.kind not in "fiub":
            raise RequestError(f"state: expected numbers, got dtype {state.dtype}")
        if state.ndim != 1 or len(state) != spec["state_dim"]:
            raise RequestError(f"state: expected {spec['state_dim']} values ({', '.join(spec['state_names'])}) "
                               f"for {name}, got shape {list(state.shape)}")
        state = state.astype(np.float32)
        if not np.isfinite(state).all():
            raise RequestError(f"state: {int((~np.isfinite(state)).sum())} value(s) are NaN or inf")
        out = {"embodiment": name, "state": state, "images": {}, "prompt": "", "scene": None}
        if self.policy.privileged:
            scene = obs.get("scene")
            want = list(self.policy.layout.scene)
            if scene is None:
                raise RequestError(f"scene: missing; this run reads ground-truth scene tokens of shape {want}")
            scene = np.asarray(scene)
            if scene.dtype.kind not in "fiu" or list(scene.shape) != want or not np.isfinite(scene).all():
                raise RequestError(f"scene: expected finite floats of shape {want}, got {scene.dtype} {list(scene.shape)}")
            out["scene"] = scene.astype(np.float32)
            return out
        prompt = obs.get("prompt")
        if not isinstance(prompt, str):
            raise RequestError(f"prompt: expected the instruction as a string, got "
                               f"{'nothing' if prompt is None else type(prompt).__name__}")
        out["prompt"] = prompt
        images = obs.get("images")
        if not isinstance(images, dict):
            raise RequestError(f"images: expected a map camera -> uint8 [H, W, 3] (the run reads "
                               f"{', '.join(spec['cameras'])}), got {'nothing' if images is None else type(images).__name__}")
        for cam in spec["cameras"]:
            if cam not in images:
                raise RequestError(f"images: missing camera {cam!r} (the run reads {', '.join(spec['cameras'])}; "
                                   f"got {', '.join(map(str, images)) or 'none'})")
            img = images[cam]
            if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                what = (f"{img.dtype} {list(img.shape)}" if isinstance(img, np.ndarray) else type(img).__name__)
                hint = " (channels last)" if isinstance(img, np.ndarray) and img.ndim == 3 and img.shape[0] == 3 else ""
                raise RequestError(f"images/{cam}: expected uint8 [H, W, 3]{hint}, got {what}")
            if min(img.shape[:2]) < 1:
                raise RequestError(f"images/{cam}: empty image {list(img.shape)}")
            out["images"][cam] = self._sized(cam, img)
        return out

    def _sized(self, cam: str, img: np.ndarray) -> np.ndarray:
        want = self.image_sizes.get(cam)
        if not want or list(img.shape[:2]) == list(want):
            return np.array(img)   # a writable copy: the wire's buffer is read-only
        import cv2

        if cam not in self.resized:
            self.resized.add(cam)
            log.warning("images/%s arrive as %dx%d; resizing to the run's %dx%d (said once)", cam, img.shape[0],
                        img.shape[1], want[0], want[1])
        return cv2.resize(img, (int(want[1]), int(want[0])), interpolation=cv2.INTER_AREA)

    def infer(self, requests: list[Request]) -> list:
        """One forward pass over the requests that are still wanted; a result or an exception each."""
        results, rows, idx = [None] * len(requests), [], []
        obs = [{**r.obs, "instruction": r.obs["prompt"]} for r in requests]
        try:   # every camera's frames of the batch through the tower at once
            rows, idx = self.policy.prepare_batch(obs), list(range(len(requests)))
        except ValueError:   # then one by one, so that one bad request fails alone
            for i, o in enumerate(obs):
                try:
                    rows.append(self.policy.prepare_batch([o])[0])
                    idx.append(i)
                except ValueError as exc:
                    results[i] = RequestError(str(exc))
        if rows:
            try:
                actions = self.policy.act_batch(rows, [requests[i].generator for i in idx], steps=self.n_a, q=self.q,
                                                guidance=self.guidance)
                for i, a in zip(idx, actions):
                    results[i] = np.ascontiguousarray(a, dtype=np.float32)
            except Exception as exc:   # a model failure is this batch's, never the server's
                log.exception("forward pass failed")
                for i in idx:
                    results[i] = RequestError(f"inference failed: {type(exc).__name__}: {exc}")
        return results


# --------------------------------------------------------------------------------------- server

class PolicyServer:
    def __init__(self, served: Served, host: str = "127.0.0.1", port: int = 8000, max_batch: int = 8,
                 api_key: str | None = None, max_message_mb: float = DEFAULT_MAX_MESSAGE_MB):
        if max_batch < 1:
            raise ValueError(f"--max-batch must be >= 1, got {max_batch}")
        self.served, self.host, self.port, self.max_batch, self.api_key = served, host, port, max_batch, api_key
        self.max_message = int(max_message_mb * 2 ** 20)
        self.queue: asyncio.Queue | None = None
        self.pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="dust-infer")
        self.ready = threading.Event()
        self.stats = {"requests": 0, "batches": 0, "errors": 0, "largest_batch": 0}
        self._server = None
        self._loop: asyncio.AbstractEventLoop | None = None

    # -- http side: health and the key, before any model work
    def _process_request(self, connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key is not None and request.headers.get("Authorization") != f"Api-Key {self.api_key}":
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong Api-Key\n")
        return None

    async def _batcher(self):
        loop = asyncio.get_running_loop()
        while True:
            first = await self.queue.get()
            batch = [first]
            while len(batch) < self.max_batch and not self.queue.empty():
                batch.append(self.queue.get_nowait())
            batch = [r for r in batch if not r.future.done()]   # a client that left mid-request
            if not batch:
                continue
            t0 = time.perf_counter()
            results = await loop.run_in_executor(self.pool, self.served.infer, batch)
            ms = (time.perf_counter() - t0) * 1e3
            self.stats["batches"] += 1
            self.stats["largest_batch"] = max(self.stats["largest_batch"], len(batch))
            for r, res in zip(batch, results):
                if not r.future.done():
                    r.future.set_result((res, ms))

    async def _handler(self, ws):
        import torch
        import websockets

        peer = ws.remote_address
        log.info("connection from %s", peer)
        gen = torch.Generator().manual_seed(0)   # a fresh connection acts as a freshly loaded Policy
        try:
            await ws.send(packb(self.served.metadata(self.max_batch, self.max_message)))
            async for message in ws:
                reply = await self._reply(message, gen)
                await ws.send(reply)
        except websockets.ConnectionClosed:
            pass
        finally:
            log.info("connection from %s closed", peer)

    async def _reply(self, message, gen) -> bytes | str:
        """The reply to one message: packed actions, an ack, or a one-line error (text, as openpi's server)."""
        try:
            if isinstance(message, str):
                raise RequestError("expected a binary msgpack message (openpi_client.msgpack_numpy), got text")
            if len(message) > self.max_message:
                raise RequestError(f"message of {len(message)} bytes is over the limit of {self.max_message} bytes "
                                   f"(--max-message-mb)")
            obs = unpackb(message)
            if isinstance(obs, dict) and "__ctrl__" in obs:
                return self._control(obs, gen)
            request = Request(self.served.validate(obs), gen, asyncio.get_running_loop().create_future())
            await self.queue.put(request)
            result, ms = await request.future
            if isinstance(result, Exception):
                raise result
            self.stats["requests"] += 1
            return packb({"actions": result, "server_timing": {"infer_ms": ms}})
        except (WireError, RequestError) as exc:
            self.stats["errors"] += 1
            return f"dustdata serve: error: {exc}"
        except Exception as exc:   # a bug here is this request's, never the server's
            log.exception("request failed")
            self.stats["errors"] += 1
            return f"dustdata serve: internal error: {type(exc).__name__}: {exc}"

    def _control(self, obs: dict, gen) -> bytes:
        ctrl = obs["__ctrl__"]
        if ctrl == "reset":
            seed = obs.get("seed", 0)
            if not isinstance(seed, int) or isinstance(seed, bool):
                raise RequestError(f"seed: expected an int, got {type(seed).__name__}")
            gen.manual_seed(seed)
            return packb({"__ack__": "reset", "seed": seed})
        if ctrl in ("episode_start", "episode_end"):   # openpi's newer client sends these
            return packb({"__ack__": ctrl})
        return packb({"__ack__": "ignored"})

    async def serve(self, on_ready=None):
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self.queue = asyncio.Queue()
        batcher = asyncio.create_task(self._batcher())
        # frames between the limit and twice it get an error reply; beyond, websockets closes (1009)
        async with serve(self._handler, self.host, self.port, compression=None, max_size=2 * self.max_message + 2 ** 20,
                         process_request=self._process_request, ping_interval=None) as server:
            self._server = server
            self.port = server.sockets[0].getsockname()[1]
            self.ready.set()
            if on_ready:
                on_ready(self)
            try:
                await server.serve_forever()
            finally:
                batcher.cancel()

    def close(self):
        if self._server is not None and self._loop is not None:
            self._loop.call_soon_threadsafe(self._server.close)


def image_sizes_of(meta: dict) -> dict:
    """The frame size of each camera the run was trained on (its datasets' manifests, where still present)."""
    sizes = {}
    for entry in meta.get("config", {}).get("data", []):
        paths = entry["path"] if isinstance(entry["path"], list) else [entry["path"]]
        for p in paths:
            try:
                m = json.loads((Path(p) / "manifest.json").read_text())
            except (OSError, ValueError):
                continue
            for cam, size in (m.get("image_size") or {}).items():
                sizes.setdefault(cam, list(size))
    return sizes


def load_served(run: str, device: str = "cpu", n_a: int = 4, q: int = 1, weights: str = "auto",
                guidance: float = 1.0) -> Served:
    from pipelines.evaluate import WEIGHTS
    from pipelines.policy import Policy, PolicyError

    policy = Policy.load(run, device=device, ema=WEIGHTS[weights])
    if guidance != 1 and policy.guidance_refusal is not None:   # refused at start, not on the first request
        raise PolicyError(f"--guidance {guidance:g}: {policy.guidance_refusal}")
    return Served(policy, str(run), n_a, q, image_sizes_of(policy.meta), guidance)


# ---------------------------------------------------------------------------------------- client

class RemotePolicy:
    """The Policy interface over a running `dustdata serve` (what `dustdata eval --server` acts through).

    Speaks the same protocol as openpi-client (this environment cannot hold that package: it pins numpy < 2)."""

    def __init__(self, url: str, api_key: str | None = None, timeout: float = 60.0):
        import inspect

        from websockets.sync.client import connect

        self.url = url if url.startswith("ws") else f"ws://{url}"
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        # a connection held across calls (websockets >= 17 asks to say so)
        direct = {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}
        try:
            self.ws = connect(self.url, compression=None, max_size=None, additional_headers=headers,
                              open_timeout=timeout, **direct)
        except Exception as exc:   # refused, timed out, rejected handshake (a wrong key: 401)
            raise ConnectionError(f"{self.url}: cannot connect to a dustdata server ({exc})") from None
        self.timeout = timeout
        self.metadata = unpackb(self.ws.recv(timeout=timeout))
        self.last_nfe = 0
        self.last_server_ms = 0.0

    @property
    def embodiments(self) -> list[str]:
        return list(self.metadata["embodiments"])

    @property
    def cameras(self) -> list[str]:
        return [] if self.metadata["privileged"] else list(self.metadata["cameras"])

    @property
    def privileged(self) -> bool:
        return bool(self.metadata["privileged"])

    @property
    def chunk(self) -> int:
        return int(self.metadata["chunk"])

    def _call(self, message: dict):
        self.ws.send(packb(message))
        reply = self.ws.recv(timeout=self.timeout)
        if isinstance(reply, str):
            raise RequestError(f"{self.url}: {reply}")
        return unpackb(reply)

    def reset(self, seed: int) -> None:
        self._call({"__ctrl__": "reset", "seed": int(seed)})

    def act(self, images, state, instruction, *, embodiment=None, steps=4, q=1, mode="joint", scene=None,
            guidance=1.0):
        m = self.metadata
        served = m.get("guidance", 1.0)
        if mode != "joint" or steps != m["n_a"] or q != m["q"] or guidance != served:
            raise ValueError(f"the server samples joint with N_A = {m['n_a']}, q = {m['q']}, guidance {served:g} "
                             f"(dustdata serve --n-a/--q/--guidance); asked for {mode} with N_A = {steps}, q = {q}, "
                             f"guidance {guidance:g}")
        obs = {"state": np.asarray(state, np.float32), "embodiment": embodiment}
        if self.privileged:
            obs["scene"] = np.asarray(scene, np.float32)
        else:
            obs["images"] = {c: np.ascontiguousarray(v, dtype=np.uint8) for c, v in images.items()}
            obs["prompt"] = instruction
        out = self._call(obs)
        self.last_nfe = 0   # the server's forward passes are not counted here
        self.last_server_ms = float(out["server_timing"]["infer_ms"])
        return np.asarray(out["actions"])

    def close(self) -> None:
        self.ws.close()


# ------------------------------------------------------------------------------------------- CLI

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dustdata serve", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="a training run (its latest checkpoint) or a ckpt-XXXXXXX folder")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default %(default)s; 0.0.0.0 for every interface)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (default %(default)s; 0 picks a free one)")
    p.add_argument("--device", default="cpu", help="torch device (default %(default)s)")
    p.add_argument("--n-a", type=int, default=4, help="Euler steps of the actions, N_A (default %(default)s)")
    p.add_argument("--q", type=int, default=1, help="vision steps per action step (default %(default)s)")
    p.add_argument("--guidance", type=float, default=1.0, metavar="W",
                   help="classifier-free guidance on the instruction, as `dustdata eval --guidance` (a run trained "
                        "with instruction_dropout > 0; default 1: off)")
    p.add_argument("--max-batch", type=int, default=8,
                   help="requests served in one forward pass at most (default %(default)s; 1: one at a time)")
    p.add_argument("--weights", choices=("auto", "ema", "raw"), default="auto",
                   help="the run's EMA weights when it kept them (auto), or choose")
    p.add_argument("--api-key", default=None, help="refuse connections without `Authorization: Api-Key KEY`")
    p.add_argument("--max-message-mb", type=float, default=DEFAULT_MAX_MESSAGE_MB,
                   help="larger observations are refused (default %(default)s)")
    p.add_argument("--ready-file", default=None, help="write {host, port} as JSON here once listening (for scripts)")
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from pipelines import checkpoint
    from pipelines.policy import PolicyError

    if args.n_a < 1 or args.q < 1 or args.max_batch < 1 or not (math.isfinite(args.guidance) and args.guidance >= 0):
        print("dustdata serve: error: --n-a, --q and --max-batch must be >= 1, --guidance a number >= 0",
              file=sys.stderr)
        return 2
    try:
        served = load_served(args.run, args.device, args.n_a, args.q, args.weights, args.guidance)
    except (checkpoint.CheckpointError, PolicyError, OSError) as exc:
        print(f"dustdata serve: error: {exc}", file=sys.stderr)
        return 2

    def ready(server: PolicyServer):
        log.info("serving %s (%s, step %s) on ws://%s:%d (max batch %d)", args.run, served.policy.meta["model"],
                 served.policy.meta.get("step"), server.host, server.port, server.max_batch)
        if args.ready_file:
            tmp = Path(args.ready_file).with_suffix(".tmp")
            tmp.write_text(json.dumps({"host": server.host, "port": server.port}))
            tmp.replace(args.ready_file)

    server = PolicyServer(served, args.host, args.port, args.max_batch, args.api_key, args.max_message_mb)
    try:
        asyncio.run(server.serve(ready))
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        print(f"dustdata serve: error: cannot listen on {args.host}:{args.port} ({exc.strerror or exc})", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
