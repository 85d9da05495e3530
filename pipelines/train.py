"""`dustdata train CONFIG.toml [--set key=value ...] [--resume]`: one trainer for both stages.

    stage "pretrain"  world-model loss only: every sample's actions are masked out (tau_A = 0, noise)
    stage "finetune"  the joint loss on the mixture; `init_from` loads a pretrained run's weights

Single process, or `torchrun --nproc-per-node N -m pipelines.train CONFIG` (DDP: gloo on CPU, nccl on
GPU; each rank reads its own shards; only rank 0 writes). batch_size is per rank and micro-step:
the global batch is batch_size x grad_accum x world size. Optimizer as the paper: AdamW (lr 1e-4,
betas 0.95/0.999, eps 1e-8, weight decay 1e-5 except biases and norms), cosine schedule with 5%
warmup. Every `ckpt_every` steps a checkpoint (pipelines/checkpoint.py) holds the weights, EMA,
optimizer, scheduler, the loss-noise RNG and the data position, so `--resume` continues a killed
run with the losses the unbroken run would have had. The run folder gets `run.json` (config,
dataset manifest hashes, model size), `metrics.jsonl`, `loss.png`, `summary.json`, and `tb/`
(TensorBoard) when the tensorboard package is installed.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import os
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import torch
import torch.distributed as dist

from dust_model import DustConfig, build, parameter_count
from pipelines import checkpoint
from pipelines.condition import instruction_channel, whitening_blocks
from pipelines.config import ConfigError, TrainConfig, load
from pipelines.data import LoaderError, MixtureSpec, loader_state, make_loader
from pipelines.machine import cpu_bf16_support

log = logging.getLogger("dustdata.train")
WM_MODELS = ("dust", "dit_decoupled", "mmdit_joint")
WHITEN_BATCHES = 64   # batches the condition's whitening is fitted on (arch.cond_whiten)


class TrainError(RuntimeError):
    """Training stopped on a fault (NaN loss, an incompatible init_from); one line with the step."""


class CheckpointMismatch(TrainError):
    """init_from or --resume names a checkpoint of another model or configuration."""


class LossModule(torch.nn.Module):
    """The model's loss as `forward`, so DDP (which hooks forward) and torch.compile wrap it."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, batch, generator):
        return self.model.loss(batch, generator=generator)


def mixture_spec(cfg: TrainConfig, data: list[dict] | None = None) -> MixtureSpec:
    """The run's mixture: its datasets (or `data`, e.g. held-out demos in an entry's place) with its layout."""
    return MixtureSpec.from_config(cfg.data if data is None else data, vision_grid=cfg.vision_grid,
                                   max_text_tokens=cfg.max_text_tokens, cameras=cfg.cameras or None,
                                   condition=cfg.condition, vision=cfg.vision or None,
                                   max_state_dim=cfg.max_state_dim, max_action_dim=cfg.max_action_dim,
                                   vlm=cfg.vlm or None, vlm_layer=cfg.vlm_layer or None,
                                   trust_remote_code=cfg.trust_remote_code, action_frame=cfg.action_frame,
                                   pixels=(cfg.frame_size, cfg.frame_rows) if cfg.frame_rows else None,
                                   shift=cfg.frame_shift if cfg.frame_rows else 0, trim_end=cfg.action_trim_end,
                                   action_norm=cfg.action_norm)


def data_paths(cfg: TrainConfig) -> list[str]:
    """Every dataset folder of the mixture, each once (a `starts` entry lists its datasets beside their whole entry)."""
    return list(dict.fromkeys(p for entry in cfg.data
                              for p in ([entry["path"]] if isinstance(entry["path"], str) else entry["path"])))


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    decay, plain = [], []
    for name, p in model.named_parameters():
        # biases (including the per-embodiment [E, out] ones) and norm weights are not decayed
        (plain if name.endswith("bias") or p.dim() < 2 or "norm" in name else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": plain, "weight_decay": 0.0}]


def cosine_with_warmup(steps: int, warmup: float):
    w = max(1, round(warmup * steps))

    def factor(step: int) -> float:
        if step < w:
            return (step + 1) / w
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - w) / max(1, steps - w))))
    return factor


def params_sha(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def reinit_slots(model: torch.nn.Module, ids: list[int], seed: int) -> None:
    """Fresh per-embodiment slots (the category-specific layers' rows of `ids`), as a new model would have."""
    from dust_model.blocks import CategorySpecificLinear

    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, CategorySpecificLinear):
                for i in ids:
                    m.weight[i] = 0.02 * torch.randn(m.weight.shape[1:], generator=g)
                    m.bias[i] = 0


class Trainer:
    def __init__(self, cfg: TrainConfig, resume: bool = False):
        self.cfg = cfg
        self.rank, self.world = (dist.get_rank(), dist.get_world_size()) if dist.is_initialized() else (0, 1)
        self.main = self.rank == 0
        want = cfg.device if cfg.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
        self.device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if want == "cuda" else want)
        if cfg.cpu_bf16 and self.device.type == "cpu" and self.main:
            if not cpu_bf16_support():
                log.warning("cpu_bf16 = true on a CPU without bf16 instructions (no avx512_bf16 or amx_bf16 in "
                            "/proc/cpuinfo): bfloat16 is emulated there and usually slower than float32")
        self.out = Path(cfg.out)
        self.spec = mixture_spec(cfg)
        info = self.spec.info()
        d_s, d_a = info["d_s"], info["d_a"]
        if d_s < 1 or d_a < 1:
            raise ConfigError("the mixture has no state/action dims (action-free video): set max_state_dim and "
                              "max_action_dim to those of the robots you will finetune on, so the head fits them")
        frames = {} if not info["pixels"] else {"frame_cameras": len(info["cameras"]), "frame_size": info["pixels"][0],
                                                "keypoints": info["pixels"][1], "frame_film": cfg.frame_film,
                                                "frame_encoder": "patches" if cfg.frames == "patches" else "keypoints",
                                                "patch_pool": cfg.patch_pool}
        for key, does in (("cond_film", "FiLMs frame tokens by the instruction"),
                          ("cond_query", "reads the frame tokens with the instruction as query")):
            if getattr(cfg, key):
                lay = info["layout"]
                if lay.scene is not None or lay.vlm is not None or not lay.cameras or not lay.text_dim:
                    raise ConfigError(f"{key} {does}: the {cfg.condition!r} condition has no frame and text tokens")
                frames[f"{key}_sources"] = len(info["cameras"]) + 1
        if cfg.cond_positions:
            lay = info["layout"]
            if lay.scene is not None or lay.vlm is not None or lay.pixels is not None or not lay.cameras:
                raise ConfigError(f"cond_positions gives the frozen tower's frame tokens their grid cell: the "
                                  f"{cfg.condition!r} condition has none" + (" (a learned encoder's keypoints carry "
                                  "their coordinates)" if lay.pixels is not None else ""))
            frames["cond_pos_cameras"] = len(lay.cameras)
        features = {tuple((d.privileged or {}).get("features", ())) for src in self.spec.sources for d in src.datasets}
        scene_features = features.pop() if len(features) == 1 else None
        self.instruction_channel = instruction_channel(info["layout"], scene_features)
        if self.cfg.arch.get("cond_whiten") and not whitening_blocks(info["layout"], scene_features):
            raise ConfigError(f"arch.cond_whiten whitens frozen frame, text or VLM features: the {cfg.condition!r} "
                              f"condition has none (its scene tokens are one-hots)")
        if cfg.instruction_dropout > 0 and self.instruction_channel is None:
            raise ConfigError(f"instruction_dropout masks the instruction's own tokens: the {cfg.condition!r} condition "
                              f"has none (a VLM fuses it with the frames; role-labelled scene tokens carry it in every "
                              f"object's role)")
        self.model_cfg = cfg.model_config(state_dim=d_s, action_dim=d_a, chunk=info["k"], vision_tokens=info["N_v"],
                                          vision_dim=info["D_v"], cond_dim=info["D_c"], **frames)
        torch.manual_seed(cfg.seed)
        self.model = build(cfg.model, self.model_cfg).to(self.device)
        self.embodiment_ids = sorted(e["id"] for e in info["embodiments"].values())
        self.trained_ids = list(self.embodiment_ids)
        self.step, self.start_batch = 0, 0
        self.generator = torch.Generator(self.device).manual_seed(cfg.seed * 1000 + self.rank)
        # fused: one kernel over all parameters instead of a Python loop over them (~30 ms of a ~330 ms CPU step
        # for `small`; bench/bench_model.py times both); the same update rule
        self.opt = torch.optim.AdamW(param_groups(self.model, cfg.weight_decay), lr=cfg.lr, betas=tuple(cfg.betas),
                                     eps=cfg.eps, fused=self.device.type in ("cpu", "cuda"))
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, cosine_with_warmup(cfg.steps, cfg.warmup))
        self.ema = {} if cfg.ema > 0 else None   # the weight average: resumed, or taken below from the start weights
        found = checkpoint.checkpoints(self.out)
        if found and not resume:
            raise ConfigError(f"{self.out}: holds checkpoints already; pass --resume to continue that run, "
                              f"or choose another out")
        data_state = None
        if resume and found:
            data_state = self._resume(found[-1])
        elif cfg.init_from:
            self._init_from(cfg.init_from)
        self.whitening = None
        if self.model_cfg.cond_whiten:
            if resume and found:
                self.whitening = checkpoint.load_meta(found[-1]).get("whitening")
            elif not cfg.init_from:   # an init_from run keeps its source's fitted whitening with its weights
                self.whitening = self._fit_whitening(info["layout"], scene_features)
        if self.ema is not None and not (resume and found):
            # from the weights training starts from: loaded (init_from) and with fitted buffers, not the random init
            self.ema = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        self.loader = make_loader(self.spec, cfg.batch_size, num_workers=cfg.num_workers, seed=cfg.seed,
                                  rank=self.rank, world_size=self.world, shuffle=cfg.shuffle, resume=data_state)
        self.loss_module = LossModule(self.model)
        self.keyframes, self.keyframe_summary, self.cond_keyframes, self.since = None, None, None, None
        if cfg.keyframe_weight > 0 or cfg.start_weight > 0 or cfg.cond_aux_keyframes > 0 or cfg.cond_aux_events:
            from pipelines.keyframes import decision_steps, keyframe_weights, start_weights

            paths = data_paths(cfg)
            try:
                if cfg.keyframe_weight > 0:
                    self.keyframes, self.keyframe_summary = keyframe_weights(paths, cfg.keyframe_weight)
                if cfg.start_weight > 0:
                    start, summary = start_weights(paths, cfg.start_steps, cfg.start_weight)
                    if self.keyframes is not None:   # both: their product, normalized to mean 1 again
                        both = {k: self.keyframes.get(k, 1.0) * w for k, w in start.items()}
                        mean = sum(both.values()) / len(both)
                        start = {k: w / mean for k, w in both.items()}
                    self.keyframes, self.keyframe_summary = start, {**(self.keyframe_summary or {}), **summary}
                if cfg.cond_aux_keyframes > 0:   # arch.cond_aux's per-sample weights; the flow loss keeps its own
                    self.cond_keyframes, summary = keyframe_weights(paths, cfg.cond_aux_keyframes)
                    self.keyframe_summary = {**(self.keyframe_summary or {}), "cond_aux": summary}
                if cfg.cond_aux_events:   # each sample's steps since its episode's last decision point
                    self.since, summary = decision_steps(paths)
                    self.keyframe_summary = {**(self.keyframe_summary or {}), "cond_aux_events": summary}
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
        if self.world > 1:
            self.loss_module = torch.nn.parallel.DistributedDataParallel(
                self.loss_module, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        if cfg.compile:
            self.loss_module = torch.compile(self.loss_module)
        self.first_keys: list[str] = []

    # -- starting points ---------------------------------------------------------------------------

    def meta(self) -> dict:
        return {"model": self.cfg.model, "model_config": self.model_cfg.to_dict(), "stage": self.cfg.stage,
                "config": self.cfg.to_dict(), "normalizer": self.spec.normalizer.to_dict(),
                "layout": self.spec.layout.to_dict(), "embedder": self.spec.embedder,
                "embodiments": self.spec.info()["embodiments"], "trained_embodiment_ids": self.trained_ids,
                "world_size": self.world, "instruction_channel": self.instruction_channel,
                **({"whitening": self.whitening} if self.whitening is not None else {}),
                **({"vlm": self.spec.vlm} if self.spec.vlm is not None else {})}

    def _fit_whitening(self, layout, scene_features) -> dict:
        """The condition encoder's whitening, fitted on WHITEN_BATCHES batches of the mixture (every rank reads
        the same ones, so every rank fits the same matrices)."""
        blocks = whitening_blocks(layout, scene_features)
        loader = make_loader(self.spec, self.cfg.batch_size, num_workers=0, seed=self.cfg.seed + 7919, rank=0,
                             world_size=1, shuffle=self.cfg.shuffle)
        it = iter(loader)
        batches = ((b["cond"], b["cond_mask"]) for b in (next(it) for _ in range(WHITEN_BATCHES)))
        try:
            report = self.model.enc.cond.fit_whitening(batches, blocks)
        except ValueError as exc:
            raise ConfigError(f"arch.cond_whiten: {exc}") from None
        del it, loader
        if self.main:
            log.warning("whitened the condition's channels %s from %d batches (effective ranks %s)",
                        [b["channels"] for b in report["blocks"]], WHITEN_BATCHES,
                        [b["effective_rank"] for b in report["blocks"]])
        return report

    def _resume(self, ckpt: Path) -> dict:
        meta = checkpoint.load_meta(ckpt)
        if meta["model"] != self.cfg.model or meta["model_config"] != self.model_cfg.to_dict():
            raise CheckpointMismatch(f"{ckpt}: was written by another model or config; it cannot be resumed here")
        self.model.load_state_dict(checkpoint.load_weights(ckpt))
        if self.ema is not None:
            self.ema = {k: v.to(self.device) for k, v in checkpoint.load_weights(ckpt, ema=True).items()}
        state = checkpoint.load_train_state(ckpt)
        self.opt.load_state_dict(state["optimizer"])
        self.sched.load_state_dict(state["scheduler"])
        self.generator.set_state(state["generators"][self.rank])
        self.step, self.trained_ids = meta["step"], meta["trained_embodiment_ids"]
        if self.main:
            log.warning("resuming %s at step %d", ckpt, self.step)
        return state["data"][self.rank]

    def _init_from(self, source: str) -> None:
        ckpt = checkpoint.resolve(source)
        meta = checkpoint.load_meta(ckpt)
        if meta["model"] != self.cfg.model:
            raise CheckpointMismatch(f"init_from {ckpt}: a {meta['model']} model, this run trains {self.cfg.model}")
        mine, defaults = self.model_cfg.to_dict(), DustConfig().to_dict()
        theirs = {k: meta["model_config"].get(k, defaults[k]) for k in mine}   # keys added since: their defaults
        # a learned frame encoder the pretrained run did not have starts fresh (a video-pretrained head, say)
        fresh_frames = theirs["frame_cameras"] == 0 and mine["frame_cameras"] > 0
        frame_keys = ("frame_cameras", "frame_size", "keypoints", "frame_width", "frame_film", "frame_aux",
                      "frame_encoder", "patch_pool") \
            if fresh_frames else ()
        # so does a FiLM of the condition by the instruction (it starts as the identity)
        fresh_film = theirs["cond_film_sources"] == 0 and mine["cond_film_sources"] > 0
        film_keys = ("cond_film_sources",) if fresh_film else ()
        # and the instruction's query over the frames (its readout starts at zero)
        fresh_query = theirs["cond_query_sources"] == 0 and mine["cond_query_sources"] > 0
        film_keys += ("cond_query_sources",) if fresh_query else ()
        # and the condition's auxiliary regression head: a training-time head, fresh here or dropped from the source
        fresh_aux = theirs["cond_aux"] == 0 and mine["cond_aux"] > 0
        film_keys += ("cond_aux", "cond_aux_starts", "cond_aux_embodiment")
        # and the frame tokens' positions (a video-pretrained head without them learns them in finetuning)
        fresh_pos = theirs["cond_pos_cameras"] == 0 and mine["cond_pos_cameras"] > 0
        pos_keys = ("cond_pos_cameras",) if fresh_pos else ()
        diff = sorted(k for k in mine if mine[k] != theirs[k]
                      and k not in ("lambda_wm", "lambda_align", "free_cond_grad", *frame_keys, *film_keys, *pos_keys))
        if diff:
            raise CheckpointMismatch(f"init_from {ckpt}: incompatible model ({', '.join(f'{k} {theirs.get(k)} vs {mine[k]}' for k in diff)}); "
                                     f"set max_state_dim/max_action_dim/vision_grid/arch to match the pretrained run")
        weights = checkpoint.load_weights(ckpt)
        if fresh_frames:
            weights.update({k: v for k, v in self.model.state_dict().items() if k.startswith("enc.frames.")})
            if self.main:
                log.warning("init_from %s: it has no frame encoder; the learned one starts fresh", ckpt)
        if fresh_film:
            weights.update({k: v for k, v in self.model.state_dict().items() if k.startswith("enc.cond_film.")})
        if fresh_query:
            weights.update({k: v for k, v in self.model.state_dict().items() if k.startswith("enc.cond_query.")})
        if fresh_pos:
            weights.update({k: v for k, v in self.model.state_dict().items() if k.startswith("enc.cond.pos.")})
        if fresh_aux or (mine["cond_aux"] > 0 and theirs["cond_aux_embodiment"] != mine["cond_aux_embodiment"]):
            weights.update({k: v for k, v in self.model.state_dict().items() if k.startswith("enc.cond_aux.")})
        elif mine["cond_aux"] == 0:   # a head this run does not train: its source's is dropped
            weights = {k: v for k, v in weights.items() if not k.startswith("enc.cond_aux.")}
        self.model.load_state_dict(weights)
        before = set(meta["trained_embodiment_ids"])
        fresh = [i for i in self.embodiment_ids if i not in before]
        reinit_slots(self.model, fresh, self.cfg.seed)
        self.trained_ids = sorted(before | set(self.embodiment_ids))
        if self.main:
            log.warning("init_from %s (step %d); fresh per-embodiment layers for ids %s", ckpt, meta["step"], fresh or "none")

    # -- the loop ----------------------------------------------------------------------------------

    def _batch(self, it) -> tuple[dict, float]:
        t = time.perf_counter()
        raw = next(it)
        wait = time.perf_counter() - t
        batch = {k: (v.to(self.device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in raw.items()}
        # each sample's action-loss weight and arch.cond_aux's (pipelines/keyframes.py)
        for member, weights in (("weight", self.keyframes), ("cond_weight", self.cond_keyframes)):
            if weights is not None:
                batch[member] = torch.tensor([weights.get(k, 1.0) for k in batch["keys"]], device=self.device)
        if self.since is not None:   # what arch.cond_aux_starts counts in place of `t`
            steps = zip(batch["keys"], batch["t"].tolist())
            batch["since"] = torch.tensor([self.since.get(k, t) for k, t in steps], device=self.device)
        if self.cfg.instruction_dropout > 0:   # these samples train the unconditional policy guidance contrasts with
            drop = torch.rand(batch["cond_mask"].shape[0], generator=self.generator, device=self.device)
            text = batch["cond"][..., self.instruction_channel] > 0.5
            batch["cond_mask"] = batch["cond_mask"] & ~(text & (drop < self.cfg.instruction_dropout)[:, None])
        if self.cfg.state_dropout > 0:   # these samples must find their way from the frames and the instruction
            drop = torch.rand(batch["state_mask"].shape[0], generator=self.generator, device=self.device)
            batch["state_mask"] = batch["state_mask"] & (drop >= self.cfg.state_dropout)[:, None]
        if self.cfg.stage == "pretrain":
            batch["action_mask"] = torch.zeros_like(batch["action_mask"])
        return batch, wait

    def train_step(self, it) -> dict:
        cfg, t0 = self.cfg, time.perf_counter()
        data_time, parts_sum, total_sum, keys = 0.0, {}, 0.0, []
        if self.device.type == "cuda" and cfg.bf16 or self.device.type == "cpu" and cfg.cpu_bf16:
            autocast = torch.autocast(self.device.type, torch.bfloat16)
        else:
            autocast = nullcontext()
        for micro in range(cfg.grad_accum):
            batch, wait = self._batch(it)
            data_time += wait
            keys += batch["keys"]
            sync = micro == cfg.grad_accum - 1 or not isinstance(self.loss_module, torch.nn.parallel.DistributedDataParallel)
            with (nullcontext() if sync else self.loss_module.no_sync()), autocast:
                total, parts = self.loss_module(batch, self.generator)
                (total / cfg.grad_accum).backward()
            if not torch.isfinite(total.detach()):
                raise TrainError(f"step {self.step + 1}: loss is {float(total.detach())} on batch {', '.join(batch['keys'][:4])}"
                                 f"{' ...' if len(batch['keys']) > 4 else ''}; stopped, the last checkpoint is kept")
            total_sum += float(total.detach()) / cfg.grad_accum
            for k, v in parts.items():
                parts_sum[k] = parts_sum.get(k, 0.0) + float(v) / cfg.grad_accum
        grad_norm = float(torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip if cfg.grad_clip > 0
                                                         else float("inf")))
        lr = self.sched.get_last_lr()[0]
        self.opt.step()
        self.sched.step()
        self.opt.zero_grad(set_to_none=True)
        if self.ema is not None:
            # warmed up as tf.train.ExponentialMovingAverage: early on the average forgets the random
            # initialization quickly (0.999 alone would still hold 22% of it after 1500 steps)
            decay = min(cfg.ema, (1 + self.step) / (10 + self.step))
            with torch.no_grad():
                for k, v in self.model.state_dict().items():
                    if v.dtype.is_floating_point:
                        self.ema[k].lerp_(v, 1 - decay)
                    else:
                        self.ema[k].copy_(v)
        self.step += 1
        if not self.first_keys:
            self.first_keys = keys[:8]
        return {"step": self.step, "samples": self.step * cfg.batch_size * cfg.grad_accum * self.world,
                "loss": total_sum, **{f"loss_{k}": v for k, v in parts_sum.items()}, "grad_norm": grad_norm,
                "lr": lr, "step_time": time.perf_counter() - t0, "data_time": data_time}

    def save(self) -> Path | None:
        gens = [self.generator.get_state()]
        data = [loader_state(self.loader, self.step * self.cfg.grad_accum - self._start_batches)]
        if self.world > 1:
            gens_all, data_all = [None] * self.world, [None] * self.world
            dist.all_gather_object(gens_all, gens[0])
            dist.all_gather_object(data_all, data[0])
            gens, data = gens_all, data_all
        if not self.main:
            return None
        state = {"optimizer": self.opt.state_dict(), "scheduler": self.sched.state_dict(), "generators": gens,
                 "data": data}
        return checkpoint.save(self.out, self.step, self.model, self.meta(), state, self.ema, self.cfg.keep)

    def fit(self) -> dict:
        cfg = self.cfg
        if self.main:
            self.out.mkdir(parents=True, exist_ok=True)
            self._write_run_json()
            self._trim_metrics()
        self._start_batches = self.step * cfg.grad_accum   # the loader was positioned here
        metrics_path = self.out / "metrics.jsonl"
        it = iter(self.loader)
        from dustdata.progress import progress

        board = tensorboard(self.out) if self.main else None
        with progress(f"{cfg.stage} {cfg.model}", cfg.steps - self.step, "steps") as bar, \
                (open(metrics_path, "a") if self.main else nullcontext()) as metrics:
            while self.step < cfg.steps:
                m = self.train_step(it)
                m["corrupt_shards"] = self.loader.dataset.corrupt_shards
                if self.main:
                    metrics.write(json.dumps(m) + "\n")
                    metrics.flush()
                    if board is not None:
                        for k, v in m.items():
                            if k not in ("step", "samples"):
                                board.add_scalar(k, v, m["step"])
                    if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                        print(self._line(m), file=sys.stderr, flush=True)
                    bar.advance()
                if self.step % cfg.ckpt_every == 0 or self.step == cfg.steps:
                    self.save()
        del it   # shuts the loader's workers down now, not when the trainer is collected
        if board is not None:
            board.close()
        return self._finish()

    def _line(self, m: dict) -> str:
        parts = " ".join(f"{k[5:]} {v:.4f}" for k, v in m.items() if k.startswith("loss_"))
        return (f"step {m['step']}/{self.cfg.steps} samples {m['samples']} loss {m['loss']:.4f} ({parts}) "
                f"grad {m['grad_norm']:.3f} lr {m['lr']:.2e} step {m['step_time'] * 1e3:.0f} ms "
                f"data {m['data_time'] * 1e3:.0f} ms" + (f" corrupt shards {m['corrupt_shards']}"
                                                         if m["corrupt_shards"] else ""))

    def _write_run_json(self) -> None:
        from dustdata.shards.files import sha256_file

        manifests = {str(p): sha256_file(Path(p) / "manifest.json") for p in data_paths(self.cfg)}
        run = {"config": self.cfg.to_dict(), "manifests_sha256": manifests, "mixture": self.spec.fingerprint,
               "model": self.cfg.model, "model_config": self.model_cfg.to_dict(),
               "parameters": parameter_count(self.model), "world_size": self.world,
               "torch": torch.__version__, "device": str(self.device)}
        if self.keyframe_summary is not None:
            run["keyframes"] = self.keyframe_summary
        (self.out / "run.json").write_text(json.dumps(run, indent=1, default=str))

    def _trim_metrics(self) -> None:
        """On resume, drop lines the killed run logged past its last checkpoint."""
        path = self.out / "metrics.jsonl"
        if path.exists():
            lines = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= self.step]
            path.write_text("".join(ln + "\n" for ln in lines))

    def _finish(self) -> dict:
        mine = {"rank": self.rank, "params_sha256": params_sha(self.model), "first_keys": self.first_keys}
        ranks = [mine]
        if self.world > 1:
            ranks = [None] * self.world
            dist.all_gather_object(ranks, mine)
        summary = {"steps": self.step, "ranks": ranks, "corrupt_shards": self.loader.dataset.corrupt_shards}
        if self.main:
            (self.out / "summary.json").write_text(json.dumps(summary, indent=1))
            plot_losses(self.out / "metrics.jsonl", self.out / "loss.png")
        return summary


def tensorboard(out: Path):
    """A SummaryWriter into out/tb when the tensorboard package is installed, else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tb"))


def plot_losses(metrics: Path, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(ln) for ln in metrics.read_text().splitlines() if ln.strip()]
    if not rows:
        return
    fig, ax = plt.subplots(figsize=(7, 4))
    for key in [k for k in rows[-1] if k.startswith("loss")]:
        ax.plot([r["step"] for r in rows if key in r], [r[key] for r in rows if key in r], label=key, lw=1)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dustdata train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", help="a TOML config (see pipelines/configs/)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (TOML value; arch.width=256, data.0.weight=2, steps=500)")
    p.add_argument("--resume", action="store_true", help="continue the run in `out` from its latest checkpoint")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="dustdata: %(message)s")
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    try:
        cfg = load(args.config, args.set)
        if distributed:
            backend = "nccl" if torch.cuda.is_available() and cfg.device != "cpu" else "gloo"
            dist.init_process_group(backend)
            if backend == "nccl":
                torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
        Trainer(cfg, resume=args.resume).fit()
        return 0
    except (ConfigError, LoaderError, TrainError, checkpoint.CheckpointError) as exc:
        print(f"dustdata train: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dustdata train: interrupted; `--resume` continues from the last checkpoint", file=sys.stderr)
        return 130
    finally:
        if distributed and dist.is_initialized():
            dist.destroy_process_group()


if __name__ == "__main__":
    sys.exit(main())
