"""The building blocks: positions, timestep embeddings, AdaLN-Zero, attention, the MMDiT and DiT blocks.

A block holds one or more token streams. Each stream has its own AdaLN-Zero modulation, driven by
the conditioning vector given for that stream (DUST: the stream's own timestep embedding), its own
q/k/v/out projections with qk-norm, and its own gated feed-forward. The streams meet only inside
the attention op: `joint` concatenates every stream's q/k/v into one SDPA call and splits the result
back; `cross` lets every stream's queries attend to the condition tokens Phi_t. An MMDiT block is a
two-stream block; a DiT block is a one-stream block.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def sincos_1d(n: int, dim: int) -> torch.Tensor:
    """[n, dim] sin-cos positions (Transformer style)."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    out = torch.zeros(n, dim)
    out[:, 0::2] = torch.sin(pos * freq)
    out[:, 1::2] = torch.cos(pos * freq)
    return out


POS_FEATURES = 64   # sin-cos features of a frame token's grid cell (CondEncoder's positions)


def sincos_2d(side: int, dim: int) -> torch.Tensor:
    """[side*side, dim] positions of a row-major grid: half the channels for the row, half for the column."""
    one = sincos_1d(side, dim // 2)
    rows = one[:, None, :].expand(side, side, dim // 2)
    cols = one[None, :, :].expand(side, side, dim // 2)
    return torch.cat([rows, cols], -1).reshape(side * side, dim)


def timestep_features(tau: torch.Tensor, dim: int = 256, scale: float = 1000.0) -> torch.Tensor:
    """[B] flow times in [0, 1] -> [B, dim] sinusoidal features of tau * 1000 (GR00T's bucket scale)."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=tau.device) / half)
    arg = (tau.float() * scale)[:, None] * freq[None]
    return torch.cat([torch.cos(arg), torch.sin(arg)], -1)


class TimestepEmbedder(nn.Module):
    def __init__(self, width: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        return self.mlp(timestep_features(tau, self.freq_dim).to(self.mlp[0].weight.dtype))


class CategorySpecificLinear(nn.Module):
    """One linear layer per embodiment, picked by id (GR00T's CategorySpecificLinear)."""

    def __init__(self, categories: int, d_in: int, d_out: int):
        super().__init__()
        self.weight = nn.Parameter(0.02 * torch.randn(categories, d_in, d_out))
        self.bias = nn.Parameter(torch.zeros(categories, d_out))

    def forward(self, x: torch.Tensor, cat: torch.Tensor) -> torch.Tensor:
        """x [B, d_in] or [B, T, d_in], cat [B] -> [B, d_out] or [B, T, d_out].

        One matmul per embodiment present in the batch (most batches hold one to three), not a [B, d_in, d_out]
        gather of the weights per sample: the gather's backward, an index_put that accumulates into the weight, was
        ~10% of a CPU training step (bench/bench_model.py times both). The same values, up to float rounding."""
        squeeze = x.dim() == 2
        x = x[:, None] if squeeze else x
        present = torch.unique(cat).tolist()
        out = None
        for c in present:
            y = torch.matmul(x, self.weight[c]) + self.bias[c]
            out = y if out is None else torch.where((cat == c)[:, None, None], y, out)
        return out[:, 0] if squeeze else out


class CategorySpecificMLP(nn.Module):
    def __init__(self, categories: int, d_in: int, hidden: int, d_out: int):
        super().__init__()
        self.fc1 = CategorySpecificLinear(categories, d_in, hidden)
        self.fc2 = CategorySpecificLinear(categories, hidden, d_out)

    def forward(self, x: torch.Tensor, cat: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.relu(self.fc1(x, cat)), cat)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


class Projections(nn.Module):
    """One stream's attention projections: q/k/v (or q only, for cross-attention), qk-norm, out."""

    def __init__(self, width: int, heads: int, kv: bool = True):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width) if kv else None
        self.q_norm = nn.RMSNorm(width // heads, eps=1e-6)
        self.k_norm = nn.RMSNorm(width // heads, eps=1e-6) if kv else None
        self.out = nn.Linear(width, width)

    def split(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        return x.view(b, n, self.heads, -1).transpose(1, 2)

    def qkv(self, x: torch.Tensor):
        k, v = self.kv(x).chunk(2, -1)
        return self.q_norm(self.split(self.q(x))), self.k_norm(self.split(k)), self.split(v)


def attend(q, k, v, mask=None) -> torch.Tensor:
    """SDPA over [B, H, N, hd] tensors -> [B, N, H*hd]."""
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    return out.transpose(1, 2).flatten(2)


class JointAttention(nn.Module):
    """Every stream projects its own q/k/v; one SDPA over the concatenation; split; per-stream out."""

    def __init__(self, streams: int, width: int, heads: int):
        super().__init__()
        self.proj = nn.ModuleList(Projections(width, heads) for _ in range(streams))

    def forward(self, xs: list[torch.Tensor], cond=None, cond_mask=None) -> list[torch.Tensor]:
        qkv = [p.qkv(x) for p, x in zip(self.proj, xs)]
        q, k, v = (torch.cat(t, dim=2) for t in zip(*qkv))
        out = attend(q, k, v).split([x.shape[1] for x in xs], dim=1)
        return [p.out(o) for p, o in zip(self.proj, out)]


class CrossAttention(nn.Module):
    """Every stream's queries (own projection) attend to the condition tokens; one shared k/v of Phi_t."""

    def __init__(self, streams: int, width: int, heads: int, cond_dim: int):
        super().__init__()
        self.proj = nn.ModuleList(Projections(width, heads, kv=False) for _ in range(streams))
        self.kv = nn.Linear(cond_dim, 2 * width)
        self.k_norm = nn.RMSNorm(width // heads, eps=1e-6)

    def forward(self, xs: list[torch.Tensor], cond: torch.Tensor, cond_mask: torch.Tensor) -> list[torch.Tensor]:
        p0 = self.proj[0]
        k, v = self.kv(cond).chunk(2, -1)
        k, v = self.k_norm(p0.split(k)), p0.split(v)
        q = torch.cat([p.q_norm(p.split(p.q(x))) for p, x in zip(self.proj, xs)], dim=2)
        out = attend(q, k, v, cond_mask[:, None, None, :]).split([x.shape[1] for x in xs], dim=1)
        return [p.out(o) for p, o in zip(self.proj, out)]


class FeedForward(nn.Sequential):
    def __init__(self, width: int, mult: int):
        super().__init__(nn.Linear(width, mult * width), nn.GELU(approximate="tanh"), nn.Linear(mult * width, width))


class Block(nn.Module):
    """AdaLN-Zero around one attention op and a feed-forward, for each of `streams` token streams.

    `cs[i]` conditions stream i's modulation: [B, width] for the whole stream or [B, N_i, width]
    per token. The modulation layers start at zero, so a fresh block is the identity.
    """

    def __init__(self, streams: int, width: int, heads: int, ff_mult: int, kind: str, cond_dim: int):
        super().__init__()
        self.kind = kind
        self.attn = JointAttention(streams, width, heads) if kind == "joint" else \
            CrossAttention(streams, width, heads, cond_dim)
        self.mod = nn.ModuleList(nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width)) for _ in range(streams))
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.ff = nn.ModuleList(FeedForward(width, ff_mult) for _ in range(streams))
        for m in self.mod:
            nn.init.zeros_(m[1].weight)
            nn.init.zeros_(m[1].bias)

    def modulation(self, cs: list[torch.Tensor]) -> list[tuple[torch.Tensor, ...]]:
        return [m(c if c.dim() == 3 else c[:, None]).chunk(6, -1) for m, c in zip(self.mod, cs)]

    def forward(self, xs: list[torch.Tensor], cs: list[torch.Tensor], cond=None, cond_mask=None) -> list[torch.Tensor]:
        mods = self.modulation(cs)
        h = [modulate(self.norm1(x), m[0], m[1]) for x, m in zip(xs, mods)]
        h = self.attn(h, cond, cond_mask)
        xs = [x + m[2] * a for x, m, a in zip(xs, mods, h)]
        return [x + m[5] * ff(modulate(self.norm2(x), m[3], m[4])) for x, m, ff in zip(xs, mods, self.ff)]


class MMDiTBlock(Block):
    """Two streams (actions, future vision), each with its own AdaLN, weights and FF; joint or cross attention."""

    def __init__(self, width: int, heads: int, ff_mult: int, kind: str, cond_dim: int):
        super().__init__(2, width, heads, ff_mult, kind, cond_dim)


class DiTBlock(Block):
    """One stream; self-attention (`joint` over one stream) or cross-attention to Phi_t."""

    def __init__(self, width: int, heads: int, ff_mult: int, kind: str, cond_dim: int):
        super().__init__(1, width, heads, ff_mult, kind, cond_dim)


def interleaved(i: int) -> str:
    """Layer i's attention: even layers cross-attend to Phi_t, odd layers self/joint-attend (GR00T's interleave)."""
    return "cross" if i % 2 == 0 else "joint"


class FinalLayer(nn.Module):
    """Norm + timestep shift/scale before a stream's decoder (DiT's final AdaLN)."""

    def __init__(self, width: int):
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mod = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        nn.init.zeros_(self.mod[1].weight)
        nn.init.zeros_(self.mod[1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.mod(c if c.dim() == 3 else c[:, None]).chunk(2, -1)
        return modulate(self.norm(x), shift, scale)


class CondEncoder(nn.Module):
    """LayerNorm of Phi_t, then optional self-attention layers over it (GR00T's vlln + vl_self_attention);
    with `width` the tokens are first projected to that width (cheaper layers, and what the blocks read).

    With `whiten`, a fixed ZCA whitening of channel blocks comes first (`fit_whitening`: the training data's
    mean and covariance of each block, over the tokens that carry it; saved with the weights as buffers). A
    frozen tower's or text model's features are strongly anisotropic (MiniLM's colour words share most of
    their direction); whitened, the directions that tell tokens apart are as large as the shared ones."""

    def __init__(self, cond_dim: int, layers: int, heads: int, width: int = 0, whiten: bool = False,
                 pos_cameras: int = 0, grid: int = 0):
        super().__init__()
        if whiten:   # identity until fitted: block -1 marks channels left as they are
            self.register_buffer("white_block", torch.full((cond_dim,), -1, dtype=torch.long))
            self.register_buffer("white_shift", torch.zeros(cond_dim))
            self.register_buffer("white_matrix", torch.eye(cond_dim))
        self.whiten = whiten
        self.norm = nn.LayerNorm(cond_dim)
        self.proj = nn.Linear(cond_dim, width) if width else nn.Identity()
        d = width or cond_dim
        # the first pos_cameras * grid^2 rows are frame tokens on a row-major grid per camera: each gets a learned
        # map of its cell's fixed 2-D sin-cos position (ACT's positions over its image features), since attention
        # over the condition is blind to the order of its rows
        self.pos_rows = pos_cameras * grid * grid
        if self.pos_rows:
            self.register_buffer("pos_grid", sincos_2d(grid, POS_FEATURES).repeat(pos_cameras, 1), persistent=False)
            self.pos = nn.Linear(POS_FEATURES, d)
        heads = math.gcd(d, heads)
        self.layers = nn.ModuleList(nn.TransformerEncoderLayer(d, heads, 4 * d, dropout=0.0, activation="gelu",
                                                               batch_first=True, norm_first=True)
                                    for _ in range(layers))

    def whitened(self, cond: torch.Tensor) -> torch.Tensor:
        """Each fitted block centred (on the tokens that carry it: a token all zero in a block stays zero
        there) and multiplied by its whitening matrix; other channels as they are."""
        if not self.whiten:
            return cond
        blocks = int(self.white_block.max()) + 1
        if blocks == 0:
            return cond
        shift = torch.zeros_like(cond)
        for b in range(blocks):
            inside = self.white_block == b
            carries = (cond[..., inside] != 0).any(-1, keepdim=True)
            shift = shift + carries * (self.white_shift * inside).to(cond.dtype)
        return (cond - shift) @ self.white_matrix.to(cond.dtype)

    @torch.no_grad()
    def fit_whitening(self, batches, blocks: list[tuple[int, int]], shrink: float = 0.1) -> dict:
        """Fit the whitening of channel blocks [lo, hi) from `batches` of (cond [B, N, D_c], cond_mask [B, N]):
        per block, the mean and covariance C = V diag(l) V^T of the real tokens that carry it, and
        W = V diag(1 / sqrt(l + shrink * mean(l))) V^T (ZCA with shrinkage: directions the data barely spans
        are not blown up). -> per block, its token count and the effective rank of C."""
        if not self.whiten:
            raise ValueError("this condition encoder was built without whitening")
        d = self.white_matrix.shape[0]
        sums = [torch.zeros(hi - lo, dtype=torch.float64) for lo, hi in blocks]
        outer = [torch.zeros(hi - lo, hi - lo, dtype=torch.float64) for lo, hi in blocks]
        counts = [0] * len(blocks)
        for cond, mask in batches:
            flat = cond.reshape(-1, d)[mask.reshape(-1).bool()].double().cpu()
            for i, (lo, hi) in enumerate(blocks):
                x = flat[:, lo:hi]
                x = x[(x != 0).any(-1)]
                sums[i] += x.sum(0)
                outer[i] += x.T @ x
                counts[i] += len(x)
        block = torch.full((d,), -1, dtype=torch.long)
        shift, matrix, report = torch.zeros(d), torch.eye(d), []
        for i, (lo, hi) in enumerate(blocks):
            if counts[i] < 2:
                raise ValueError(f"condition channels [{lo}, {hi}): {counts[i]} tokens carry them; "
                                 f"too few to whiten")
            mean = sums[i] / counts[i]
            cov = outer[i] / counts[i] - torch.outer(mean, mean)
            lam, vec = torch.linalg.eigh(cov)
            lam = lam.clamp(min=0)
            w = vec @ torch.diag(1 / torch.sqrt(lam + shrink * lam.mean())) @ vec.T
            block[lo:hi], shift[lo:hi], matrix[lo:hi, lo:hi] = i, mean.float(), w.float()
            report.append({"channels": [lo, hi], "tokens": counts[i],
                           "effective_rank": round(float(lam.sum() ** 2 / (lam ** 2).sum().clamp(min=1e-30)), 1)})
        self.white_block.copy_(block)
        self.white_shift.copy_(shift)
        self.white_matrix.copy_(matrix)
        return {"blocks": report, "shrink": shrink}

    def forward(self, cond: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        cond = self.proj(self.norm(self.whitened(cond)))
        if self.pos_rows:
            pos = self.pos(self.pos_grid.to(cond.dtype))
            cond = torch.cat([cond[:, :self.pos_rows] + pos, cond[:, self.pos_rows:]], 1)
        for layer in self.layers:
            cond = layer(cond, src_key_padding_mask=~mask)
        return cond
