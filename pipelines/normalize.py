"""Per-embodiment normalization of state and action from `dustdata stats` output (stats.json).

Used by the training loader and, through its JSON form, by the Policy at inference.
"""
from __future__ import annotations

import numpy as np

from dustdata.embodiment import Embodiment

ACTION_FRAMES = ("absolute", "relative")   # the relative frame: chunk rows minus the state they start from
# how a run maps its continuous action dims: "spec" as the embodiment's schema says (per field), or one mode for all
# of them (a binary or unnormalized dim keeps its own)
ACTION_NORMS = ("spec", "min_max", "q99", "mean_std")


def _affine(mode: str, s: dict, i: int) -> tuple[float, float]:
    """(offset, scale) of one dimension."""
    if mode == "binary":
        return 0.5, 0.5
    if mode == "none":
        return 0.0, 1.0
    if mode == "mean_std":
        offset, scale = s["mean"][i], s["std"][i]
    else:
        lo, hi = (s["min"][i], s["max"][i]) if mode == "min_max" else (s["q01"][i], s["q99"][i])
        offset, scale = (hi + lo) / 2, (hi - lo) / 2
    # A constant dimension keeps scale 1: it maps to 0, and back to itself.
    return float(offset), float(scale) if scale > 1e-8 else 1.0


def combine(parts: list[dict]) -> dict:
    """One embodiment's statistics over several datasets: exact count, mean, std, min and max; for the
    quantiles their envelope (exact ones need the values: merge the datasets and run `dustdata stats`)."""
    if len(parts) == 1:
        return parts[0]
    n = np.array([p["count"] for p in parts], np.float64)[:, None]
    mean, std = np.array([p["mean"] for p in parts]), np.array([p["std"] for p in parts])
    m = (n * mean).sum(0) / n.sum()
    var = (n * (std ** 2 + mean ** 2)).sum(0) / n.sum() - m ** 2
    return {"count": int(n.sum()), "mean": m.tolist(), "std": np.sqrt(np.maximum(var, 0)).tolist(),
            "min": np.min([p["min"] for p in parts], 0).tolist(), "max": np.max([p["max"] for p in parts], 0).tolist(),
            "q01": np.min([p["q01"] for p in parts], 0).tolist(), "q99": np.max([p["q99"] for p in parts], 0).tolist()}


class Normalizer:
    """Per-embodiment affine maps x' = (x - offset) / scale from stats.json, as each field's norm says.

    min_max: [min, max] -> [-1, 1]. q99: [q01, q99] -> [-1, 1], clipped there. mean_std: zero mean, unit
    std. binary: {0, 1} -> {-1, 1} (the range of the others), and `denormalize_action` maps it back to
    {0, 1} by sign (a gripper command is open or closed). `to_dict`/`from_dict` is plain JSON.
    """

    def __init__(self, embodiments: dict[str, dict]):
        self.embodiments = embodiments
        self._by = {**embodiments, **{e["id"]: e for e in embodiments.values()}}

    @classmethod
    def from_stats(cls, specs: dict[str, Embodiment], stats: dict[str, dict], action_frame: str = "absolute",
                   action_norm: str = "spec") -> "Normalizer":
        """specs: name -> Embodiment; stats: name -> {"state": summary, "action": summary, "action_relative":
        summary} (dustdata.stats). action_frame "relative": every chunk row of an action dim paired with a
        state dim (Embodiment.relative_index) is taken relative to the sample's state s_t first, and
        normalized by the statistics of those differences. action_norm other than "spec": that mode for every
        continuous action dim (binary and "none" dims keep theirs), e.g. mean_std for chunk offsets whose
        min and max are a few large moves' (min_max then squeezes the small ones near a grasp together)."""
        if action_frame not in ACTION_FRAMES:
            raise ValueError(f"action_frame must be one of {', '.join(ACTION_FRAMES)}, got {action_frame!r}")
        if action_norm not in ACTION_NORMS:
            raise ValueError(f"action_norm must be one of {', '.join(ACTION_NORMS)}, got {action_norm!r}")
        out = {}
        for name, emb in specs.items():
            entry = {"id": emb.id}
            for which in ("state", "action"):
                modes = emb.norm_modes(which)
                if which == "action" and action_norm != "spec":
                    modes = [m if m in ("binary", "none") else action_norm for m in modes]
                source = stats[name].get(which) if modes else None
                if which == "action" and modes and action_frame == "relative":
                    source = stats[name].get("action_relative")
                    if source is None:
                        raise KeyError(f"{name}: stats.json has no relative action statistics (written by "
                                       f"`dustdata stats` since action_frame was added): re-run it")
                maps = [_affine(m, source, i) for i, m in enumerate(modes)] if modes else []
                entry[which] = {"norm": modes, "offset": [o for o, _ in maps], "scale": [s for _, s in maps]}
            if action_frame == "relative" and emb.dim_names("action"):
                entry["action"]["state_index"] = emb.relative_index()
            out[name] = entry
        return cls(out)

    def relative(self, embodiment: str | int) -> bool:
        """Whether this embodiment's actions are normalized relative to the state (denormalizing needs it)."""
        return any(i >= 0 for i in self._params(embodiment, "action").get("state_index", []))

    def to_dict(self) -> dict:
        return {"embodiments": self.embodiments}

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        return cls(d["embodiments"])

    def _params(self, embodiment: str | int, which: str) -> dict:
        if embodiment not in self._by:
            raise KeyError(f"no normalization for embodiment {embodiment!r} (has {', '.join(self.embodiments)})")
        return self._by[embodiment][which]

    def normalize(self, embodiment: str | int, state: np.ndarray, action: np.ndarray | None = None):
        """-> (state', action') float32; state [..., d_s], action [..., k, d_a] (None passes through)."""
        out = []
        for which, x in (("state", state), ("action", action)):
            p = self._params(embodiment, which)
            x = None if x is None else np.asarray(x, np.float32)
            if x is not None and x.shape[-1] != len(p["offset"]):
                raise ValueError(f"embodiment {embodiment!r}: {which} has {x.shape[-1]} dims, "
                                 f"expected {len(p['offset'])}")
            if x is not None and which == "action" and self.relative(embodiment):
                idx = np.asarray(p["state_index"])
                x = x.copy()
                x[..., idx >= 0] -= np.asarray(state, np.float32)[..., None, idx[idx >= 0]]   # a_{t+i} - s_t
            out.append(None if x is None else self._forward(p, x))
        return tuple(out)

    @staticmethod
    def _forward(p: dict, x: np.ndarray) -> np.ndarray:
        y = (x - np.asarray(p["offset"], np.float32)) / np.asarray(p["scale"], np.float32)
        clip = np.array([m == "q99" for m in p["norm"]], bool)
        y[..., clip] = np.clip(y[..., clip], -1.0, 1.0)
        return y

    def denormalize_action(self, embodiment: str | int, action: np.ndarray, state: np.ndarray | None = None
                           ) -> np.ndarray:
        """Normalized action [..., d] (d >= d_a: padding dims are dropped) -> [..., d_a] in the robot's units;
        `state` [..., d_s] (robot units, the state the chunk was planned from) when the frame is relative."""
        p = self._params(embodiment, "action")
        a = np.asarray(action, np.float32)
        if a.shape[-1] < len(p["offset"]):
            raise ValueError(f"embodiment {embodiment!r}: action has {a.shape[-1]} dims, expected {len(p['offset'])}")
        a = a[..., :len(p["offset"])]
        x = a * np.asarray(p["scale"], np.float32) + np.asarray(p["offset"], np.float32)
        binary = np.array([m == "binary" for m in p["norm"]], bool)
        x[..., binary] = (a[..., binary] > 0).astype(np.float32)
        if self.relative(embodiment):
            if state is None:
                raise ValueError(f"embodiment {embodiment!r}: actions are relative to the state; pass state=")
            idx = np.asarray(p["state_index"])
            s = np.asarray(state, np.float32)
            x[..., idx >= 0] += s[..., idx[idx >= 0]] if x.ndim == s.ndim else s[..., None, idx[idx >= 0]]
        return x
