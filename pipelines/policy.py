"""The inference Policy: a trained run, its frozen encoders and normalizer, behind one `act` call.

    policy = Policy.load("runs/finetune")          # the latest checkpoint (EMA weights if the run kept them)
    chunk = policy.act({"side": rgb, "wrist": rgb}, state, "open the red drawer",
                       embodiment="dustbench_arm", steps=4, q=1, mode="joint")   # [k, d_a], robot units

Frames are embedded live with the run's vision tower (the one its datasets were embedded with:
`tiny` is rebuilt from its seed; a real tower is loaded from the folder the datasets were embedded
from, or from `vision="siglip:DIR"`, and must hash the same),
pooled and laid out exactly as the training loader does (pipelines/condition.py), rounded through
float16 as the stored embeddings were. The state is normalized with the run's statistics and the
sampled chunk de-normalized. `reset(seed)` seeds the sampling noise, so an episode is reproducible.

A run with a learned frame encoder (`frames = "learned"`) gets each layout camera's frame resized to the
run's size exactly as the loader resized the JPEGs (pipelines/condition.frame_pixels) and encodes it itself;
the frozen tower is then not run at inference.

A run conditioned on a VLM (`condition = "vlm"` or `"vlm_live"`) loads that VLM instead of the tower and
MiniLM: from the local folder its datasets were embedded from (or `vlm="vlm:DIR"`), weights and processor
files hash-checked, and builds the same token states live from the frames and the instruction.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from dust_model import DustConfig, build
from pipelines import checkpoint
from pipelines.condition import (ConditionLayout, build_condition, frame_pixels, instruction_channel, scene_condition,
                                 vlm_condition)
from pipelines.normalize import Normalizer


log = logging.getLogger(__name__)


class PolicyError(ValueError):
    """A run cannot serve as a policy, or an act call is malformed; one line naming what."""


class Policy:
    def __init__(self, model, meta: dict, tower, text, device: str = "cpu", vlm=None):
        self.model, self.meta, self.tower, self.text, self.vlm = model.eval(), meta, tower, text, vlm
        self.device = torch.device(device)
        self.cfg: DustConfig = model.cfg
        self.layout = ConditionLayout.from_dict(meta["layout"])
        self.normalizer = Normalizer.from_dict(meta["normalizer"])
        self.info = {n: e for n, e in meta["embodiments"].items() if e["action_dim"] > 0}
        self.generator = torch.Generator(self.device).manual_seed(0)
        # the condition channel marking the instruction's tokens (what guidance masks); runs from before it was
        # recorded: the frames + text layout's text source, and none for a scene
        self.instruction_channel = meta["instruction_channel"] if "instruction_channel" in meta else \
            instruction_channel(self.layout)
        self.last_nfe = 0
        self.ema = False   # whether the weights are the run's EMA (set by load)
        self._cut_warned = False

    @classmethod
    def load(cls, run: str | Path, vision: str | None = None, device: str = "cpu", ema: bool | None = None,
             vlm: str | None = None) -> "Policy":
        from dustdata.embed import load_text, load_vision

        ckpt = checkpoint.resolve(run)
        meta = checkpoint.load_meta(ckpt)
        model = build(meta["model"], DustConfig.from_dict(meta["model_config"]))
        has_ema = (ckpt / "ema.safetensors").is_file()
        if ema and not has_ema:
            raise PolicyError(f"{ckpt}: no EMA weights in this checkpoint (the run was trained with ema = 0)")
        use_ema = has_ema if ema is None else ema
        model.load_state_dict(checkpoint.load_weights(ckpt, ema=use_ema))
        if meta.get("vlm"):   # the condition is the VLM's alone: no tower or MiniLM at inference
            policy = cls(model.to(device), dict(meta, checkpoint=str(ckpt)), None, None, device,
                         vlm=_load_vlm(ckpt, meta["vlm"], vlm, device))
            policy.ema = bool(use_ema)
            return policy
        want = meta["embedder"]
        if vision is None:
            if want.get("backend") == "tiny":
                vision = "tiny"
            elif want.get("model") and Path(want["model"]).is_dir():   # where it was embedded from; hash checked below
                vision = f"{want['backend']}:{want['model']}"
            else:
                raise PolicyError(f"{ckpt}: its datasets were embedded with {want.get('backend')}:{want.get('model')}; "
                                  f"pass vision='{want.get('backend')}:DIR' (the local checkpoint)")
        tower = load_vision(vision, device)
        if tower.weights_sha256 != want.get("weights_sha256"):
            raise PolicyError(f"{vision}: weights differ from the tower the run's datasets were embedded with "
                              f"({want.get('model')})")
        text = load_text(device)
        if text.weights_sha256 != want["text"]["weights_sha256"]:
            raise PolicyError("the MiniLM text model differs from the one the run's instructions were embedded with")
        policy = cls(model.to(device), dict(meta, checkpoint=str(ckpt)), tower, text, device)
        policy.ema = bool(use_ema)
        return policy

    @property
    def embodiments(self) -> list[str]:
        return list(self.info)

    @property
    def cameras(self) -> list[str]:
        return list(self.layout.cameras)

    @property
    def privileged(self) -> bool:
        """Conditioned on ground-truth scene tokens (`scene=` in act), not on frames and the instruction."""
        return self.layout.scene is not None

    @property
    def chunk(self) -> int:
        return self.cfg.chunk

    def reset(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))

    def condition(self, images: dict[str, np.ndarray], instruction: str, scene: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
        return self.conditions([(images, instruction, scene)])[0]

    def conditions(self, observations: list[tuple]) -> list[tuple[np.ndarray, np.ndarray]]:
        """(images, instruction, scene) each -> (cond, cond_mask); the frames of a camera go through the tower
        together (one forward pass per camera and frame size, however many observations)."""
        if self.layout.vlm is not None:
            return self._vlm_conditions(observations)
        if self.privileged:
            out = []
            for _, _, scene in observations:
                if scene is None or np.shape(scene) != self.layout.scene:
                    raise PolicyError(f"this policy is conditioned on privileged scene tokens: pass scene= of shape "
                                      f"{list(self.layout.scene)}, got {None if scene is None else list(np.shape(scene))}")
                out.append(scene_condition(scene))
            return out
        for images, _, _ in observations:
            if not any(cam in images for cam in self.layout.cameras):
                raise PolicyError(f"no image for any of the policy's cameras {self.cameras} (got {sorted(images)})")
        frames = [{} for _ in observations]
        if self.layout.pixels is not None:   # the model encodes the frames: only which cameras are present here
            return [build_condition({c: None for c in self.layout.cameras if c in images},
                                    *self._text(instruction), self.layout) for images, instruction, _ in observations]
        for cam in self.layout.cameras:
            by_shape: dict[tuple, list[int]] = {}
            for i, (images, _, _) in enumerate(observations):
                if cam in images:
                    by_shape.setdefault(np.shape(images[cam]), []).append(i)
            for idx in by_shape.values():
                stack = np.stack([np.asarray(observations[i][0][cam], np.uint8) for i in idx])
                for i, tokens in zip(idx, self.tower.pooled(stack)):
                    frames[i][cam] = tokens.astype(np.float32)
        return [build_condition(f, *self._text(instruction), self.layout)
                for f, (_, instruction, _) in zip(frames, observations)]

    def _text(self, instruction: str) -> tuple[np.ndarray, np.ndarray]:
        text = self.text.embed([instruction])
        return text["tokens"][0].astype(np.float32), text["mask"][0]

    def pixels(self, images: dict[str, np.ndarray]) -> np.ndarray:
        """The learned frame encoder's input: uint8 [n_cams, S, S, 3], zeros for a camera not given."""
        size = self.layout.pixels[0]
        out = np.zeros((len(self.layout.cameras), size, size, 3), np.uint8)
        for i, cam in enumerate(self.layout.cameras):
            if cam in images:
                frame = np.asarray(images[cam])
                if frame.ndim != 3 or frame.shape[-1] != 3:
                    raise PolicyError(f"camera {cam!r}: expected an RGB frame [H, W, 3], got shape {list(frame.shape)}")
                out[i] = frame_pixels(frame, size)
        return out

    def _vlm_conditions(self, observations: list[tuple]) -> list[tuple[np.ndarray, np.ndarray]]:
        """The VLM's token states over every layout camera's frame (in the layout's order) and the instruction."""
        for images, _, _ in observations:
            missing = [c for c in self.layout.cameras if c not in images]
            if missing:
                raise PolicyError(f"no image for camera {missing[0]!r}: this policy's VLM condition reads "
                                  f"{', '.join(self.cameras)} (got {', '.join(sorted(images)) or 'none'})")
        got = self.vlm.embed([([np.asarray(images[c], np.uint8) for c in self.layout.cameras], instruction or "")
                              for images, instruction, _ in observations])
        lengths = got["mask"].sum(1)
        if lengths.max(initial=0) > self.layout.tokens and not self._cut_warned:
            self._cut_warned = True
            log.warning("a VLM prompt of %d tokens is cut to the %d the run was trained with (said once)",
                        int(lengths.max()), self.layout.tokens)
        return [vlm_condition(t[:n], self.layout) for t, n in zip(got["tokens"], lengths)]

    def prepare(self, images: dict[str, np.ndarray], state: np.ndarray, instruction: str, *,
                embodiment: str | None = None, scene: np.ndarray | None = None) -> dict:
        """One observation as the model's inputs (numpy, unbatched): what act_batch stacks."""
        return self.prepare_batch([{"images": images, "state": state, "instruction": instruction,
                                    "embodiment": embodiment, "scene": scene}])[0]

    def prepare_batch(self, observations: list[dict]) -> list[dict]:
        """Observations {images, state, instruction, embodiment, scene} -> act_batch's rows."""
        names = []
        for o in observations:
            name = o.get("embodiment") or self.embodiments[0]
            if name not in self.info:
                raise PolicyError(f"the policy cannot act for {name!r}; it was trained for {', '.join(self.embodiments)}")
            names.append(name)
        conds = self.conditions([(o.get("images") or {}, o.get("instruction", ""), o.get("scene")) for o in observations])
        rows = []
        for name, o, (cond, cond_mask) in zip(names, observations, conds):
            state_n, _ = self.normalizer.normalize(name, np.asarray(o["state"], np.float32))
            padded, mask = np.zeros(self.cfg.state_dim, np.float32), np.zeros(self.cfg.state_dim, bool)
            padded[:len(state_n)], mask[:len(state_n)] = state_n, True
            rows.append({"embodiment": name, "cond": cond, "cond_mask": cond_mask, "state": padded, "state_mask": mask,
                         "raw_state": np.asarray(o["state"], np.float32)})
            if self.layout.pixels is not None:
                rows[-1]["pixels"] = self.pixels(o.get("images") or {})
        return rows

    @property
    def guidance_refusal(self) -> str | None:
        """Why `guidance` does not apply to this run, or None: the condition must have the instruction's own tokens
        to mask, and the run must have been trained with `instruction_dropout`, so its velocity without them means
        something."""
        if self.instruction_channel is None:
            return ("this run's condition has no tokens of the instruction's own to mask (a VLM's fused sequence, or "
                    "role-labelled scene tokens)")
        if not self.meta.get("config", {}).get("instruction_dropout", 0) > 0:
            return ("this run was trained with instruction_dropout = 0, so it never learned to act without the "
                    "instruction; train with instruction_dropout > 0 (e.g. 0.1)")
        return None

    @property
    def guidable(self) -> bool:
        return self.guidance_refusal is None

    @torch.no_grad()
    def act_batch(self, rows: list[dict], generators: list[torch.Generator] | None = None, *, steps: int = 4,
                  q: int = 1, mode: str = "joint", guidance: float = 1.0) -> list[np.ndarray]:
        """Prepared observations (see prepare) in one forward pass; each row's noise from its own generator
        (default: the policy's), so a row's actions do not depend on what it is batched with. `guidance` w != 1:
        classifier-free guidance on the instruction (dust_model/sampling.py), for a run trained with
        `instruction_dropout` (without it the unconditional velocity was never trained)."""
        cfg, dev, b = self.cfg, self.device, len(rows)
        stack = {key: torch.from_numpy(np.stack([r[key] for r in rows])).to(dev)
                 for key in ("cond", "cond_mask", "state", "state_mask", "pixels") if key in rows[0]}
        batch = {**stack,
                 "action": torch.zeros(b, cfg.chunk, cfg.action_dim, device=dev),
                 "action_mask": torch.zeros(b, cfg.chunk, cfg.action_dim, dtype=torch.bool, device=dev),
                 "future": torch.zeros(b, cfg.vision_tokens, cfg.vision_dim, device=dev),
                 "future_mask": torch.zeros(b, dtype=torch.bool, device=dev),
                 "embodiment": torch.tensor([self.info[r["embodiment"]]["id"] for r in rows], device=dev)}
        if guidance != 1:
            if self.guidance_refusal is not None:
                raise PolicyError(f"guidance {guidance:g}: {self.guidance_refusal}")
            batch["cond_text"] = batch["cond"][..., self.instruction_channel] > 0.5
        out = self.model.sample(batch, steps=steps, q=q, mode=mode, generator=generators or [self.generator] * b,
                                guidance=guidance)
        self.last_nfe = out["nfe"]
        actions = out["action"].float().cpu().numpy()
        # a relative-frame run's chunk is relative to the state it was planned from
        return [self.normalizer.denormalize_action(r["embodiment"], a, r["raw_state"]) for r, a in zip(rows, actions)]

    def act(self, images: dict[str, np.ndarray], state: np.ndarray, instruction: str, *, embodiment: str | None = None,
            steps: int = 4, q: int = 1, mode: str = "joint", scene: np.ndarray | None = None,
            guidance: float = 1.0) -> np.ndarray:
        row = self.prepare(images, state, instruction, embodiment=embodiment, scene=scene)
        return self.act_batch([row], steps=steps, q=q, mode=mode, guidance=guidance)[0]


def _load_vlm(ckpt: Path, want: dict, spec: str | None, device: str):
    """The run's VLM: from `spec` or the folder its condition was made with; weights and processor hash-checked."""
    from dustdata.embed import EmbedError
    from dustdata.embed.vlm import load_vlm, strip_spec

    if spec is None:
        if not Path(want["model"]).is_dir():
            raise PolicyError(f"{ckpt}: its condition is the VLM at {want['model']} ({want.get('architecture')}), "
                              f"not on this machine; pass vlm='vlm:DIR' (the local copy)")
        spec = want["model"]
    try:
        vlm = load_vlm(spec, layer=want["layer"], device=device, trust_remote_code=want.get("trust_remote_code", False))
    except EmbedError as exc:
        raise PolicyError(str(exc)) from None
    for key, what in (("weights_sha256", "weights"), ("processor_sha256", "processor files (tokenizer, templates)")):
        if getattr(vlm, key) != want.get(key):
            raise PolicyError(f"vlm:{strip_spec(spec)}: {what} differ from the VLM the run's condition was made with "
                              f"({want['model']})")
    return vlm
