"""Can anything read the named object off the first frame and the instruction? (bench/diagnosis_notes.md, note 53)

The vision policies choose their object at chance (DIAGNOSIS.md section 11), though every episode's first frame
shows the candidates and the instruction names one. Their only teacher of that choice is the flow loss on the
few samples of each episode where the way is not yet visible in the arm's own motion. This probe asks the
question without the policy: a small network is trained, with the answer given directly (the named object's xy,
regressed), on the first frames of N layouts per task, and scored on layouts it never saw by the choice its
answer implies (the candidate nearest the predicted xy: the policy's `first` stage counts the same candidates).

If a directly supervised reader cannot choose from these inputs, the policy cannot either, whatever its loss;
if one can, the inputs hold the choice and what the policy lacks is the teaching. Readers (`--readers`):

    set      the diagnose set probe: the sentence vector as one query of a cross-attention over the frame cells
    fuse     the policy's condition encoder: two self-attention layers over the frame cells, the instruction's
             token states and one readout token (GR00T's vl_self_attention; `arch.cond_layers = 2`)
    film     the frame cells FiLM'd by the sentence vector (RT-1, BC-Z), then the same two layers
    keypoints       `frames = "learned"`'s conv stack and spatial softmax over the raw frames, then `fuse`'s layers
    keypoints_film  the same with its conv blocks FiLM'd by the sentence vector (`frame_film`, RT-1's conditioning)
    policy   the vision policy's own condition path, built by dust_model: Phi_t laid out as the loader lays it,
             `frames = "patches"` with `frame_film` (cells FiLM'd before the condition encoder's LayerNorm), the
             condition encoder (`arch.cond_layers = 2`, width 128), and `arch.cond_aux`'s readout: the mean of the
             text tokens after it, through its MLP (`policy_nofilm`: the same without the FiLM)

The frames are the raw cells `frames = "patches"` gives the head (each camera's frame cut into g x g cells, each
area-averaged to p x p pixels, with its 2-D sin-cos position and the camera's one-hot); the instruction is
MiniLM's token states, as `dustdata embed` stores them. Prints one JSON object per (reader, layouts) and writes
them all to --out.

    python bench/binding_probe.py --layouts 100,400 --readers set,fuse,film

`--policy RUN,...` scores trained policy runs on the same held-out layouts instead, open loop: the way the first
chunk each samples from the first frame points after `--way-step` actions (the policy's own choice, as the
diagnose `first` stage counts it closed loop), and for a run with `arch.cond_aux` the way its condition
regression head's chunk points (what the condition alone holds of the choice, whatever the head makes of it).

    python bench/binding_probe.py --policy out/diag/runs/dust-vision-...-s0 --readers ""
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

TEST_SEED = 30_000   # held-out layouts: seeds from here, as the held-out demos' (bench/diagnose.py HELD_OUT_SEED)
TEXT_TOKENS = 16
HINDSIGHT = (4, 8, 16)   # control steps after the first frame at which the demo's gripper xy is kept


def scenes(task: str, seeds: range, cache: Path) -> dict:
    """First frames (side, wrist: uint8 [n, 2, S, S, 3]), instructions, candidate xy [n, c, 2] and the named
    candidate's index, of `task` reset from each seed; cached in `cache`."""
    path = cache / f"{task}-{seeds.start}-{seeds.stop}.npz"
    if path.exists():
        z = np.load(path)
        return {k: z[k] for k in z.files}
    from dustdata.sim.dustbench.env import make_env
    sys.path.insert(0, str(REPO / "bench"))
    from which_object import candidates

    from dustdata.sim.dustbench.experts import make_expert
    from dustdata.sim.dustbench.record import NOISE

    env = make_env(task, "dustbench_cartesian", seeds.start, 96)   # the robot of the demos
    frames, texts, xy, named, tcp = [], [], [], [], []
    for seed in seeds:
        obs = env.reset(seed)
        frames.append(np.stack([obs["images"]["side"], obs["images"]["wrist"]]))
        c, t = candidates(env)
        texts.append(obs["instruction"]), xy.append(c), named.append(t)
        # where a demo's gripper is after 0, 4, 8, 16 control steps: what the demos themselves teach of the way
        expert, way = make_expert(env, NOISE, seed), [env.robot.tcp(env.data)[:2].copy()]
        for step in range(1, HINDSIGHT[-1] + 1):
            obs, _, _ = env.step(expert.act(obs), render=False)
            if step in HINDSIGHT:
                way.append(env.robot.tcp(env.data)[:2].copy())
        tcp.append(np.stack(way))
    got = {"frames": np.stack(frames), "text": np.array(texts), "xy": np.stack(xy).astype(np.float32),
           "named": np.array(named), "tcp": np.stack(tcp).astype(np.float32)}
    cache.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **got)
    return got


def cells(frames: np.ndarray, grid: int, pool: int) -> np.ndarray:
    """uint8 [n, cams, S, S, 3] -> float32 [n, cams g^2, 3 p^2]: each cell area-averaged to p x p, RGB in [-1, 1]."""
    n, cams, s = frames.shape[:3]
    x = frames.astype(np.float32) / 127.5 - 1.0
    f = s // (grid * pool)
    x = x.reshape(n, cams, grid * pool, f, grid * pool, f, 3).mean(axis=(3, 5))
    x = x.reshape(n, cams, grid, pool, grid, pool, 3).transpose(0, 1, 2, 4, 3, 5, 6)
    return x.reshape(n, cams * grid * grid, -1)


def text_tokens(texts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MiniLM's token states [n, TEXT_TOKENS, 384] and their mask, one encoder pass per distinct instruction."""
    from dustdata.embed import load_text

    model = load_text()
    uniq = sorted(set(texts.tolist()))
    got = model.embed(uniq)
    tok = np.zeros((len(uniq), TEXT_TOKENS, model.dim), np.float32)
    mask = np.zeros((len(uniq), TEXT_TOKENS), bool)
    for i in range(len(uniq)):
        states = got["tokens"][i][got["mask"][i]][:TEXT_TOKENS]
        tok[i, :len(states)], mask[i, :len(states)] = states, True
    where = {t: i for i, t in enumerate(uniq)}
    idx = np.array([where[t] for t in texts.tolist()])
    return tok[idx], mask[idx]


def reader(kind: str, d_cell: int, d_text: int, n_cells: int, width: int = 128, heads: int = 4, layers: int = 2,
           size: int = 64):
    """One of the readers (the module docstring); inputs (cells [B, n, d_cell] or, for the keypoint readers, uint8
    frames [B, 2, S, S, 3]), the instruction's token states [B, L, d_text] and their mask -> the answer [B, 2]."""
    import torch
    from torch import nn

    from dust_model import DustConfig
    from dust_model.encoders import PixelEncoder

    if kind.startswith("policy"):
        return policy_reader(kind == "policy", d_text, size)
    keypoints = kind.startswith("keypoints")
    if keypoints:   # `frames = "learned"`'s encoder as the policy builds it: a conv stack and a spatial softmax,
        # 16 keypoints per camera; keypoints_film FiLMs its conv blocks by the sentence vector (`frame_film`)
        cfg = DustConfig(vision_dim=64, cond_dim=64 + d_text + 3, frame_cameras=2, frame_size=size,
                         frame_film=kind == "keypoints_film")
        n_cells = 2 * cfg.keypoints

    class Reader(nn.Module):
        def __init__(self):
            super().__init__()
            self.enc = PixelEncoder(cfg) if keypoints else None
            self.cell = nn.Linear(self.enc.feature_dim if keypoints else d_cell, width)
            self.slot = nn.Parameter(torch.randn(n_cells, width) * 0.02)   # learned (camera, cell) embedding
            self.text = nn.Linear(d_text, width)
            self.sent = nn.Linear(d_text, width)
            if kind == "film":
                self.film = nn.Linear(d_text, 2 * width)
                nn.init.zeros_(self.film.weight), nn.init.zeros_(self.film.bias)
            if kind == "set":
                self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
            else:
                self.read = nn.Parameter(torch.randn(1, 1, width) * 0.02)
                layer = nn.TransformerEncoderLayer(width, heads, 4 * width, 0.0, batch_first=True, norm_first=True)
                self.fuse = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
            self.head = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, 128), nn.GELU(), nn.Linear(128, 2))

        def forward(self, c, t, m):
            sent = (t * m[..., None]).sum(1) / m.sum(1, keepdim=True).clamp(min=1)
            if keypoints:
                c = self.enc.features(c, None, sent if cfg.frame_film else None)
            x = self.cell(c) + self.slot
            if kind == "film":
                g, b = self.film(sent).chunk(2, -1)
                x = x * (1 + g[:, None]) + b[:, None]
            if kind == "set":
                q = self.sent(sent)[:, None]
                return self.head(self.attn(q, x, x, need_weights=False)[0][:, 0])
            seq = torch.cat([self.read.expand(len(c), -1, -1), x, self.text(t)], 1)
            pad = torch.cat([torch.zeros(len(c), 1 + x.shape[1], dtype=torch.bool), ~m], 1)
            return self.head(self.fuse(seq, src_key_padding_mask=pad)[:, 0])

    return Reader()


def policy_reader(film: bool, d_text: int, size: int):
    """The policy's condition path as a reader (the module docstring): raw frames [B, 2, S, S, 3], the instruction's
    token states and mask -> [B, 2], through Encoders.condition and Encoders.cond_regression (chunk 1, 2 dims)."""
    import torch
    from torch import nn

    from dust_model import preset
    from dust_model.encoders import Encoders
    from pipelines.condition import ConditionLayout, build_condition

    lay = ConditionLayout(("side", "wrist"), vision_dim=64, text_dim=d_text, grid=4, max_text_tokens=TEXT_TOKENS,
                          pixels=(size, 16))
    cfg = preset("small", vision_dim=64, cond_dim=lay.dim, frame_cameras=2, frame_size=size, keypoints=16,
                 frame_encoder="patches", patch_pool=size // 4 // 4, frame_film=film, cond_layers=2, cond_width=128,
                 cond_aux=1.0, chunk=1, action_dim=2)

    class Reader(nn.Module):
        def __init__(self):
            super().__init__()
            self.enc = Encoders(cfg, vision=False)

        def forward(self, frames, t, m):
            cond, mask = build_condition({"side": None, "wrist": None}, t.numpy(), m.numpy(), lay)
            batch = {"cond": torch.from_numpy(cond), "cond_mask": torch.from_numpy(mask), "pixels": frames}
            out = self.enc.condition(batch)
            return self.enc.cond_regression(batch["cond"], batch["cond_mask"], out)[:, 0]

    return Reader()


def answer(d: dict, target: str) -> np.ndarray:
    """The regression target [n, 2]: `named`, the named object's xy; `way<K>`, the demo's gripper displacement
    after K control steps (what the demos teach, with no label of which object is named)."""
    if target == "named":
        return np.stack([x[i] for x, i in zip(d["xy"], d["named"])])
    k = int(target.removeprefix("way"))
    if k not in HINDSIGHT:
        raise SystemExit(f"--target way<K>: K is one of {HINDSIGHT}, got {k}")
    return d["tcp"][:, 1 + HINDSIGHT.index(k)] - d["tcp"][:, 0]


def chosen(d: dict, pred: np.ndarray, target: str) -> np.ndarray:
    """The candidate each prediction implies: the nearest to a predicted xy, or (a predicted way) the one whose
    direction from the gripper's start is nearest the way (largest cosine, as `which_object.py --first`)."""
    if target == "named":
        return np.array([np.argmin(np.linalg.norm(c - p, axis=1)) for c, p in zip(d["xy"], pred)])
    out = []
    for c, p, start in zip(d["xy"], pred, d["tcp"][:, 0]):
        to = c - start
        out.append(np.argmax(to @ p / (np.linalg.norm(to, axis=1) * np.linalg.norm(p) + 1e-9)))
    return np.array(out)


def fit(kind: str, train: dict, test: dict, steps: int, seed: int = 0, batch: int = 128, lr: float = 1e-3,
        target: str = "named", shift: int = 0) -> dict:
    """Train one reader on `train`'s answers; score it on `test`: the choice its answer implies, and R^2. `shift`:
    the training frames of a reader of raw frames moved by up to that many pixels per batch, as the loader's
    `frame_shift` moves them (never the test frames)."""
    import torch

    from dust_model.blocks import POS_FEATURES, sincos_2d

    torch.manual_seed(seed)
    n_cells = train["cells"].shape[1]
    grid = int(round((n_cells // 2) ** 0.5))
    pos = np.tile(sincos_2d(grid, POS_FEATURES).numpy(), (2, 1))
    cam = np.repeat(np.eye(2, dtype=np.float32), grid * grid, 0)
    extra = np.concatenate([pos, cam], 1)

    def inputs(d):
        if kind.startswith(("keypoints", "policy")):   # the raw frames, as the policy's loader gives them
            return (torch.tensor(d["frames"]), torch.tensor(d["tok"]), torch.tensor(d["mask"]))
        c = np.concatenate([d["cells"], np.broadcast_to(extra, (len(d["cells"]), *extra.shape))], -1)
        return (torch.tensor(c, dtype=torch.float32), torch.tensor(d["tok"]), torch.tensor(d["mask"]))

    y = answer(train, target)
    mu, sd = y.mean(0), y.std(0) + 1e-6
    ct, tt, mt = inputs(train)
    yt = torch.tensor((y - mu) / sd, dtype=torch.float32)
    net = reader(kind, ct.shape[-1] if ct.dim() == 3 else 0, tt.shape[-1], n_cells, size=train["frames"].shape[2])
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=steps, pct_start=0.05)
    g = torch.Generator().manual_seed(seed)
    t0 = time.time()
    from pipelines.data import shift_frames

    rng = np.random.default_rng(seed)
    for _ in range(steps):
        idx = torch.randint(len(ct), (batch,), generator=g)
        frames = ct[idx]
        if shift and frames.dtype == torch.uint8:
            frames = torch.from_numpy(shift_frames(frames.numpy(), shift, rng))
        loss = torch.nn.functional.mse_loss(net(frames, tt[idx], mt[idx]), yt[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    net.eval()
    with torch.no_grad():
        pred = torch.cat([net(*(a[i:i + 512] for a in inputs(test))) for i in range(0, len(test["cells"]), 512)])
    pred = pred.numpy() * sd + mu
    truth = answer(test, target)
    r2 = 1 - ((pred - truth) ** 2).sum(0) / ((truth - truth.mean(0)) ** 2).sum(0)
    right = chosen(test, pred, target) == test["named"]
    per_task = {t: round(float(right[test["task"] == t].mean()), 3) for t in dict.fromkeys(test["task"].tolist())}
    return {"choice": round(float(right.mean()), 3), "per_task": per_task, "r2": [round(float(v), 3) for v in r2],
            "train_loss": round(float(loss.detach()), 4), "wall_s": round(time.time() - t0)}


def policy_choice(run: Path, test: dict, step: int = 4, batch: int = 50) -> dict:
    """A trained run on the held-out layouts, open loop from each first frame: the candidate the way of its sampled
    first chunk picks (xy of its `step`-th action, from the gripper's start), and with arch.cond_aux that of its
    condition regression head's chunk."""
    import torch

    from dustdata.sim.dustbench.env import make_env
    from pipelines.policy import Policy

    policy = Policy.load(run)
    policy.reset(0)
    home = {}
    for task in dict.fromkeys(test["task"].tolist()):   # every layout of a task starts from one home state
        env = make_env(task, "dustbench_cartesian", TEST_SEED, test["full"].shape[2])
        home[task] = np.asarray(env.reset(TEST_SEED)["state"], np.float32)
    ways = {"policy": [], **({"head": []} if policy.cfg.cond_aux > 0 else {})}
    t0 = time.time()
    for i in range(0, len(test["text"]), batch):
        obs = [{"images": {"side": f[0], "wrist": f[1]}, "state": home[task], "instruction": str(text)}
               for f, text, task in zip(test["full"][i:i + batch], test["text"][i:i + batch],
                                        test["task"][i:i + batch])]
        rows = policy.prepare_batch(obs)
        start = np.stack([r["raw_state"][:2] for r in rows])
        chunks = np.stack(policy.act_batch(rows))
        ways["policy"].append(chunks[:, step - 1, :2] - start)
        if "head" in ways:
            stack = {k: torch.from_numpy(np.stack([r[k] for r in rows])) for k in ("cond", "cond_mask", "pixels")
                     if k in rows[0]}
            with torch.no_grad():
                enc = policy.model.enc
                ids = torch.tensor([policy.info[r["embodiment"]]["id"] for r in rows])
                pred = enc.cond_regression(stack["cond"], stack["cond_mask"], enc.condition(stack), ids).numpy()
            head = [policy.normalizer.denormalize_action(r["embodiment"], a, r["raw_state"]) for r, a in zip(rows, pred)]
            ways["head"].append(np.stack(head)[:, step - 1, :2] - start)
    out = {"run": run.name, "way_step": step, "wall_s": round(time.time() - t0)}
    for name, parts in ways.items():   # a way: the candidate whose direction from the start is nearest it
        right = chosen(test, np.concatenate(parts), "way4") == test["named"]
        out[name] = {"choice": round(float(right.mean()), 3), "per_task": {
            t: round(float(right[test["task"] == t].mean()), 3) for t in dict.fromkeys(test["task"].tolist())}}
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--layouts", default="100,400", help="training layouts per task (seeds 0..N-1), comma-separated")
    p.add_argument("--test", type=int, default=100, help="held-out layouts per task (seeds from 30000)")
    p.add_argument("--readers", default="set,fuse,film")
    p.add_argument("--grid", type=int, default=4)
    p.add_argument("--pool", type=int, default=6, help="pixels per cell side after area-averaging")
    p.add_argument("--target", default="named", help="named (the named object's xy) or way4/way8/way16 (the "
                   "demo's gripper displacement after that many control steps)")
    p.add_argument("--frame-size", type=int, default=64, help="keypoint readers: frames resized to this square "
                   "(`frame_size`, the learned encoder's default)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (one-cycle); the policy trains at 3e-4")
    p.add_argument("--shift", type=int, default=0, help="readers of raw frames (keypoints, policy): move the training "
                   "frames by up to this many pixels, as `frame_shift` (the policy's default 4) does")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache", type=Path, default=REPO / "out" / "binding_probe")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "diagnosis" / "binding_probe.json")
    p.add_argument("--policy", default="", help="trained runs to score open loop on the held-out layouts (see above), "
                   "comma-separated; their results go to --out under `policy-<run>`")
    p.add_argument("--way-step", type=int, default=4, help="--policy: the action of the first chunk whose xy is the way")
    args = p.parse_args()

    import cv2
    import torch

    from dustdata.sim.dustbench import TASKS

    torch.set_num_threads(2)
    sizes = [int(v) for v in args.layouts.split(",")]

    def gather(seeds: range) -> dict:
        parts = [scenes(t, seeds, args.cache) for t in TASKS]
        frames = np.concatenate([q["frames"] for q in parts])
        text = np.concatenate([q["text"] for q in parts])
        tok, mask = text_tokens(text)
        small = frames if args.frame_size == frames.shape[2] else np.stack([[cv2.resize(
            f, (args.frame_size, args.frame_size), interpolation=cv2.INTER_AREA) for f in two] for two in frames])
        return {"frames": small, "cells": cells(frames, args.grid, args.pool), "tok": tok, "mask": mask, "text": text,
                "full": frames, "task": np.concatenate(
                [[t] * len(q["text"]) for t, q in zip(TASKS, parts)]), "xy": [x for q in parts for x in q["xy"]],
                "named": np.concatenate([q["named"] for q in parts]), "tcp": np.concatenate([q["tcp"] for q in parts]),
                "rank": np.concatenate([np.arange(len(q["text"])) for q in parts])}   # the layout's place in its task

    def first(d: dict, n: int) -> dict:
        keep = np.flatnonzero(d["rank"] < n)
        return {k: [v[i] for i in keep] if isinstance(v, list) else v[keep] for k, v in d.items()}

    test = gather(range(TEST_SEED, TEST_SEED + args.test))
    chance = float(np.mean([1 / len(x) for x in test["xy"]]))
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    for run in [Path(r) for r in args.policy.split(",") if r]:
        key = f"policy-{run.name}-way{args.way_step}-t{args.test}"
        if key not in results:
            results[key] = {**policy_choice(run, test, args.way_step), "test_per_task": args.test,
                            "chance": round(chance, 3)}
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(results, indent=1) + "\n")
        print(json.dumps({key: results[key]}), flush=True)
    if not [k for k in args.readers.split(",") if k]:
        return 0
    every = gather(range(0, max(sizes)))
    for n in sizes:
        train = first(every, n)
        for kind in [k for k in args.readers.split(",") if k]:   # none: only record the scenes
            frames = f"f{args.frame_size}" if kind.startswith(("keypoints", "policy")) else f"g{args.grid}p{args.pool}"
            key = f"{kind}-{args.target}-n{n}-{frames}-steps{args.steps}b{args.batch}-s{args.seed}" + \
                ("" if args.lr == 1e-3 else f"-lr{args.lr:g}") + (f"-shift{args.shift}" if args.shift else "")
            if key in results:
                print(json.dumps({key: results[key]}), flush=True)
                continue
            got = fit(kind, train, test, args.steps, args.seed, args.batch, args.lr, target=args.target,
                      shift=args.shift)
            results[key] = {**got, "layouts_per_task": n, "test_per_task": args.test, "target": args.target,
                            "steps": args.steps, "batch": args.batch, "lr": args.lr, "shift": args.shift,
                            "chance": round(chance, 3)}
            print(json.dumps({key: results[key]}), flush=True)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
