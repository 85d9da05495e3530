"""Readout probes of the named object's xy (bench/DIAGNOSIS.md, note 12): can a learned readout find where the
instruction's object is, from the frozen tokens or from the raw frames, on layouts it has not seen?

Three readouts, each fitted on the 150 training demos' samples and scored on the 30 held-out demos (other
layouts), R^2 of the named object's x and y on both splits (train beside held-out shows memorizing):
  attn  one cross-attention layer, the instruction's sentence vector as the query, over the frozen side + wrist
        tokens at grid 4 and 8, without and with 2-D sin-cos positions added to the keys/values;
  ss    a spatial softmax over the frozen tokens: a per-token detector (shared by every token, FiLM'd by the
        sentence vector) -> softmax over each camera's tokens -> expected grid coordinates -> MLP;
  pix   the same spatial softmax over a small conv net trained on the raw frames (48 x 48), no frozen tower.

Needs bench/diagnose.py's data (out/diag/data: robot-priv, robot_heldout-priv). Slow on 2 cores: attn ~6 min,
ss ~1.5 min, pix ~72 s per epoch (--pix-epochs, default 10). Prints one JSON object per readout.

    python bench/probe_readouts.py --out out/diag --readouts attn,ss,pix
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

import diagnose as D  # noqa: E402
from dust_model.blocks import sincos_2d  # noqa: E402
from dustdata.sim.dustbench import TASKS  # noqa: E402

TEXT_DIM = 384


def token_table(ds: Path, grid: int):
    t = D.probe_table(ds, grid)
    order = np.concatenate([np.flatnonzero(t["task"] == k) for k in TASKS])
    tgt = np.concatenate([D.targets(t["priv"][t["task"] == k])["target"] for k in TASKS])
    return t["x"][order], tgt


def pixel_table(ds: Path, size: int):
    import cv2
    from safetensors.numpy import load_file

    from dustdata.samples import decode_npy
    from dustdata.shards.manifest import load_manifest
    from dustdata.shards.rewrite import read_samples

    m = load_manifest(ds)
    table = load_file(ds / m["embedder"]["instructions"]["path"])["sentence"]
    index = json.loads((ds / m["embedder"]["instructions"]["index"]).read_text())
    want = {"side.jpg", "wrist.jpg", "privileged.npy", "instruction.txt", "meta.json"}
    im, sent, priv, task = [], [], [], []
    for shard in m["shards"]:
        for _, s in read_samples(ds / shard["path"], lambda k, x: x in want):
            im.append(np.stack([cv2.resize(cv2.imdecode(np.frombuffer(s[c], np.uint8), cv2.IMREAD_COLOR), (size, size),
                                           interpolation=cv2.INTER_AREA) for c in ("side.jpg", "wrist.jpg")]))
            sent.append(table[index[s["instruction.txt"].decode()]])
            priv.append(decode_npy(s["privileged.npy"]).astype(np.float32))
            task.append(json.loads(s["meta.json"])["episode"].rsplit("_", 2)[0])
    im, sent, priv, task = np.stack(im), np.stack(sent), np.stack(priv), np.array(task)
    order = np.concatenate([np.flatnonzero(task == k) for k in TASKS])
    tgt = np.concatenate([D.targets(priv[task == k])["target"] for k in TASKS])
    return im[order], sent[order], tgt


class Attn(torch.nn.Module):
    def __init__(self, dv, n, grid, pos, w=64, heads=4):
        super().__init__()
        self.dv, self.n = dv, n
        self.kv, self.q = torch.nn.Linear(dv, w), torch.nn.Linear(TEXT_DIM, w)
        self.register_buffer("pe", torch.cat([sincos_2d(grid, w)] * 2) if pos else torch.zeros(2 * n, w))
        self.cam = torch.nn.Parameter(torch.zeros(2, 1, w))
        self.att = torch.nn.MultiheadAttention(w, heads, batch_first=True)
        self.out = torch.nn.Sequential(torch.nn.Linear(w + TEXT_DIM, 128), torch.nn.GELU(), torch.nn.Linear(128, 2))

    def forward(self, x):
        b, nv = x.shape[0], self.n * self.dv
        tok, sent = x[:, :2 * nv].reshape(b, 2 * self.n, self.dv), x[:, 2 * nv:]
        kv = self.kv(tok) + self.pe + torch.cat([self.cam[0].expand(self.n, -1), self.cam[1].expand(self.n, -1)])
        o, _ = self.att(self.q(sent)[:, None], kv, kv)
        return self.out(torch.cat([o[:, 0], sent], -1))


class TokenSoftmax(torch.nn.Module):
    def __init__(self, dv, n, grid, k=4, w=64):
        super().__init__()
        self.dv, self.n = dv, n
        self.tok, self.film = torch.nn.Linear(dv, w), torch.nn.Linear(TEXT_DIM, 2 * w)
        self.det = torch.nn.Sequential(torch.nn.GELU(), torch.nn.Linear(w, k))
        r = (torch.arange(grid) + 0.5) / grid * 2 - 1
        yy, xx = torch.meshgrid(r, r, indexing="ij")
        self.register_buffer("coord", torch.stack([xx.ravel(), yy.ravel()], -1))
        self.out = torch.nn.Sequential(torch.nn.Linear(2 * 2 * k, 64), torch.nn.GELU(), torch.nn.Linear(64, 2))

    def forward(self, x):
        b, nv = x.shape[0], self.n * self.dv
        tok, sent = x[:, :2 * nv].reshape(b, 2, self.n, self.dv), x[:, 2 * nv:]
        g, bb = self.film(sent).chunk(2, -1)
        att = self.det(self.tok(tok) * (1 + g[:, None, None]) + bb[:, None, None]).softmax(2)
        return self.out(torch.einsum("bcnk,nd->bckd", att, self.coord).reshape(b, -1))


class PixelSoftmax(torch.nn.Module):
    def __init__(self, size, w=32, k=4):
        super().__init__()
        self.size = size
        self.conv = torch.nn.Sequential(torch.nn.Conv2d(3, w, 3, padding=1), torch.nn.GELU(),
                                        torch.nn.Conv2d(w, w, 3, padding=1))
        self.film = torch.nn.Linear(TEXT_DIM, 2 * w)
        self.det = torch.nn.Sequential(torch.nn.GELU(), torch.nn.Conv2d(w, k, 1))
        r = (torch.arange(size) + 0.5) / size * 2 - 1
        yy, xx = torch.meshgrid(r, r, indexing="ij")
        self.register_buffer("coord", torch.stack([xx.ravel(), yy.ravel()], -1))
        self.out = torch.nn.Sequential(torch.nn.Linear(2 * 2 * k, 64), torch.nn.GELU(), torch.nn.Linear(64, 2))

    def forward(self, im, sent):
        b, s = im.shape[0], self.size
        h = self.conv(im.reshape(b * 2, s, s, 3).permute(0, 3, 1, 2))
        g, bb = self.film(sent).repeat_interleave(2, 0).chunk(2, -1)
        att = self.det(h * (1 + g[:, :, None, None]) + bb[:, :, None, None]).flatten(2).softmax(-1)
        return self.out((att @ self.coord).reshape(b, -1))


def fit(net, inputs_tr, y_tr, inputs_te, y_te, epochs, log_every=0):
    """AdamW 1e-3, weight decay 0.05, batches of 64, MSE on standardized targets -> R^2 held-out and train."""
    my, sy = y_tr.mean(0), y_tr.std(0)
    b = torch.tensor((y_tr - my) / sy, dtype=torch.float32)
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=0.05)
    g, n = torch.Generator().manual_seed(0), len(b)

    def score(inputs, y):
        net.eval()
        with torch.no_grad():
            p = torch.cat([net(*[a[i:i + 512] for a in inputs]) for i in range(0, len(y), 512)]).numpy() * sy + my
        net.train()
        return [round(D.r2(p[:, [i]], y[:, [i]]), 3) for i in range(2)]

    for ep in range(epochs):
        perm = torch.randperm(n, generator=g)
        for i in range(0, n, 64):
            idx = perm[i:i + 64]
            opt.zero_grad()
            torch.nn.functional.mse_loss(net(*[a[idx] for a in inputs_tr]), b[idx]).backward()
            opt.step()
        if log_every and ep % log_every == log_every - 1:
            print(f"  epoch {ep + 1}: held-out {score(inputs_te, y_te)}", flush=True)
    return {"held_out": score(inputs_te, y_te), "train": score(inputs_tr, y_tr), "epochs": epochs}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=REPO / "out" / "diag")
    p.add_argument("--readouts", default="attn,ss,pix")
    p.add_argument("--pix-epochs", type=int, default=10)
    p.add_argument("--pix-size", type=int, default=48)
    p.add_argument("--more", action="store_true", help="fit on the 100 demos per task of diagnose's `demos100` "
                   "variants (out/diag/data/robot + robot_more) instead of 25: do the readouts generalize with 4x "
                   "the layouts? (held-out demos unchanged; writes readouts-more.json)")
    args = p.parse_args()
    torch.set_num_threads(2)
    tr_ds, te_ds = [args.out / "data" / "robot-priv"], args.out / "data" / "robot_heldout-priv"
    if args.more:
        more = args.out / "data" / "robot_more"
        if not (more / "manifest.json").exists():
            raise SystemExit(f"{more}: no such dataset (run bench/diagnose.py with a demos100 variant first)")
        tr_ds.append(D.privileged(more, args.out / "data" / "robot_more-priv"))
    results = {}
    for readout in args.readouts.split(","):
        t0 = time.time()
        if readout in ("attn", "ss"):
            for grid in (4, 8):
                x_tr, y_tr = (np.concatenate(v) for v in zip(*(token_table(d, grid) for d in tr_ds)))
                x_te, y_te = token_table(te_ds, grid)
                dv = (x_tr.shape[1] - TEXT_DIM) // (2 * grid * grid)
                mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
                a = torch.tensor((x_tr - mu) / sd, dtype=torch.float32)
                c = torch.tensor((x_te - mu) / sd, dtype=torch.float32)
                for pos in ((False, True) if readout == "attn" else (None,)):
                    torch.manual_seed(0)
                    net = Attn(dv, grid * grid, grid, pos) if readout == "attn" else TokenSoftmax(dv, grid * grid, grid)
                    name = f"{readout} grid {grid}" + ("" if pos is None else f" positions {'on' if pos else 'off'}")
                    results[name] = fit(net, [a], y_tr, [c], y_te, 60)
                    print(json.dumps({name: results[name]}), flush=True)
        elif readout == "pix":
            im_tr, s_tr, y_tr = (np.concatenate(v) for v in zip(*(pixel_table(d, args.pix_size) for d in tr_ds)))
            im_te, s_te, y_te = pixel_table(te_ds, args.pix_size)
            f = lambda a: torch.tensor(a, dtype=torch.float32) / 127.5 - 1  # noqa: E731
            torch.manual_seed(0)
            name = f"pix {args.pix_size}x{args.pix_size}"
            results[name] = fit(PixelSoftmax(args.pix_size), [f(im_tr), torch.tensor(s_tr)], y_tr,
                                [f(im_te), torch.tensor(s_te)], y_te, args.pix_epochs, log_every=5)
            print(json.dumps({name: results[name]}), flush=True)
        else:
            raise SystemExit(f"unknown readout {readout!r} (attn, ss, pix)")
        print(f"{readout}: {time.time() - t0:.0f} s", flush=True)
    path = args.out / "diagnose" / ("readouts-more.json" if args.more else "readouts.json")
    path.write_text(json.dumps(results, indent=1) + "\n")
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
