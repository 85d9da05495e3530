"""Closed-loop evaluation on DustBench: success rates with 95% intervals, latency, a table and a chart.

    dustdata eval runs/finetune --tasks open_drawer,press_button --episodes 10 --q 1,4 --zero-vision
    dustdata eval expert --episodes 5                 # the scripted expert: the harness's upper bound

    results = evaluate("runs/finetune", tasks=["open_drawer"], episodes=10, qs=[1, 4], zero_vision=True)

A setting (a row) is one way of sampling the policy: joint sampling with N_A action steps and q vision
steps per action step, or zero-vision. Every setting runs the same episodes: episode e of seed set s
of a task gets the seed derived from (s, task, e), which lays out the scene (env.reset) and seeds the
policy's sampling noise (policy.reset), so a result depends on the seeds only, never on --workers.
An episode re-plans every `exec_horizon` control steps: one act call gives a chunk of k actions, the
first H of them are executed open-loop, then the policy sees the new frames and is called again.
The default H = k // 2 re-plans halfway through each chunk: fresh frames at twice the calls of H = k.
An episode ends at success or at the task's horizon. The expert is closed-loop, so it acts with
chunks of one action (H = 1): it is re-queried every step instead of replaying a stale action.
With `ensemble` M (ACT's temporal ensembling) the action executed at step t is the weighted mean of every
chunk planned so far that covers t, weight exp(-M i) for the i-th oldest of them (M = 0: a plain mean;
larger M trusts the newest plan more); the policy then re-plans every step unless H is given.
With noise = "episode" every act call of an episode starts its denoising from the same noise (the policy is
re-seeded with the episode's seed before each call) instead of fresh noise per call: where the policy is unsure
between modes (which button), consecutive plans then tend to pick the same one instead of switching.
With guidance W != 1 every act call samples with classifier-free guidance on the instruction (a run trained
with `instruction_dropout`; dust_model/sampling.py): the velocity is v_free + W (v_cond - v_free), so W > 1
exaggerates what the instruction changes, e.g. which of two drawers the arm sets off toward.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import zlib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

# dustdata.sim.dustbench imports mujoco: it is imported inside functions, so that a worker process
# can set LP_NUM_THREADS before mujoco (and its software GL) is first loaded.

NOISE = ("fresh", "episode")   # each act call's initial noise: new, or the episode's own every call
DEFAULT_EXPERT_NOISE = 0.003   # m: the noise of the recorded demonstrations (dustbench.record.NOISE)


class EvalError(ValueError):
    """An evaluation is refused; one line naming the task, embodiment, run or option."""


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a success rate; (0, 1) when there are no trials."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return 0.0 if successes == 0 else centre - half, 1.0 if successes == n else centre + half


def episode_seed(seed_set: int, task: str, episode: int) -> int:
    return int(np.random.SeedSequence([seed_set, zlib.crc32(task.encode()), episode]).generate_state(1)[0] >> 1)


# ------------------------------------------------------------------------------------ the policies

class ExpertPolicy:
    """The scripted expert behind the Policy interface. It is closed-loop and privileged (it reads the
    simulator, not the frames), so its chunk is one action: the evaluator re-queries it every step
    rather than replaying a stale action. `bind(env)` hands it the episode's simulator."""

    cameras: list[str] = []
    chunk = 1
    last_nfe = 0

    def __init__(self, noise: float = DEFAULT_EXPERT_NOISE):
        from dustdata.sim.dustbench import EMBODIMENTS

        self.noise, self.embodiments = noise, list(EMBODIMENTS)
        self._seed, self._expert = 0, None

    def reset(self, seed: int) -> None:
        self._seed = seed

    def bind(self, env) -> None:
        from dustdata.sim.dustbench import make_expert

        self._expert = make_expert(env, self.noise, self._seed)

    def act(self, images, state, instruction, *, embodiment, steps=4, q=1, mode="joint") -> np.ndarray:
        return self._expert.act()[None].astype(np.float32)


def resolve(spec, expert_noise: float = DEFAULT_EXPERT_NOISE) -> tuple[object, dict]:
    """(what every process loads, the run identity): `expert`, a policy object as it is, or for a training
    run (its latest checkpoint) or a ckpt-XXXXXXX folder the checkpoint folder, fixed once, so workers
    load the same one even while the run writes newer checkpoints."""
    if not isinstance(spec, (str, Path)):
        return spec, {"spec": type(spec).__name__}
    if str(spec) == "expert":
        return "expert", {"spec": "expert", "noise": expert_noise}
    if not Path(spec).is_dir():
        raise EvalError(f"{spec}: no such run or checkpoint folder (or pass `expert`)")
    from pipelines import checkpoint

    try:
        ckpt = checkpoint.resolve(spec)
        meta = checkpoint.load_meta(ckpt)
    except checkpoint.CheckpointError as exc:
        raise EvalError(str(exc)) from None
    return str(ckpt), {"spec": str(spec), "checkpoint": str(ckpt.resolve()), "step": meta.get("step"),
                       "model": meta.get("model"), "stage": meta.get("stage")}


WEIGHTS = {"auto": None, "ema": True, "raw": False}   # which weights of a checkpoint: auto = EMA when kept


def load_policy(spec, expert_noise: float = DEFAULT_EXPERT_NOISE, weights: str = "auto"):
    """A resolved spec (see resolve) -> an object with the Policy interface."""
    if not isinstance(spec, str):
        return spec
    if spec == "expert":
        return ExpertPolicy(expert_noise)
    if spec.startswith(("ws://", "wss://")):   # a running `dustdata serve`
        from pipelines.serve import RemotePolicy

        try:
            return RemotePolicy(spec)
        except ConnectionError as exc:
            raise EvalError(str(exc)) from None
    from pipelines import checkpoint
    from pipelines.policy import Policy, PolicyError

    try:
        return Policy.load(spec, ema=WEIGHTS[weights])
    except (checkpoint.CheckpointError, PolicyError) as exc:
        raise EvalError(str(exc)) from None


def default_out(spec) -> Path:
    if not isinstance(spec, (str, Path)):
        raise EvalError("evaluating a policy object: pass out=")
    if str(spec) == "expert":
        return Path("eval-expert")
    from pipelines.checkpoint import PATTERN

    spec = Path(spec)
    # beside the run's checkpoints, not inside one: the trainer prunes old checkpoint folders
    return spec.parent / "eval" / spec.name if PATTERN.match(spec.name) else spec / "eval"


# ------------------------------------------------------------------------------------- rollouts

@dataclass(frozen=True)
class Setting:
    mode: str   # "joint" or "zero_vision"
    q: int

    @property
    def name(self) -> str:
        return f"q={self.q}" if self.mode == "joint" else "zero-vision"


@dataclass(frozen=True)
class Job:
    setting: Setting
    task: str
    seed_set: int
    episode: int
    seed: int
    video: str | None   # write the side camera of this rollout here (MP4)
    rerun: bool = False  # return its trace for the rerun recording (dustdata.viz.rerun_log.RolloutTrace)


class Rollouts:
    """One process's policy (loaded once) and environments (one per task, re-seeded per episode)."""

    def __init__(self, policy, embodiment: str, image_size: int, n_a: int, exec_horizon: int,
                 ensemble: float | None = None, noise: str = "fresh", guidance: float = 1.0):
        self.policy = policy
        self.embodiment, self.image_size, self.n_a, self.h = embodiment, image_size, n_a, exec_horizon
        self.ensemble, self.noise, self.guidance = ensemble, noise, guidance
        self.envs = {}

    def env(self, task: str):
        from dustdata.sim.dustbench import make_env

        if task not in self.envs:
            self.envs[task] = make_env(task, self.embodiment, seed=0, image_size=self.image_size)
        return self.envs[task]

    def start(self, task: str, seed: int, render: bool) -> tuple:
        env = self.env(task)
        obs = env.reset(seed=seed, render=render)
        self.policy.reset(seed)
        if hasattr(self.policy, "bind"):   # a privileged policy (the expert) reads the simulator itself
            self.policy.bind(env)
        return env, obs

    def act(self, obs: dict, setting: Setting, env=None) -> np.ndarray:
        images = {cam: obs["images"][cam] for cam in self.policy.cameras if cam in obs["images"]}
        extra = {}
        if getattr(self.policy, "privileged", False):   # the ceiling: ground-truth scene tokens, no frames
            from dustdata.sim.dustbench.privileged import observe, scene_binding

            shape = getattr(getattr(self.policy, "layout", None), "scene", None)   # which scene tokens it was trained on
            extra["scene"] = observe(env, binding=scene_binding(shape))[0]
        if self.guidance != 1:
            extra["guidance"] = self.guidance
        return np.asarray(self.policy.act(images, obs["state"], obs["instruction"], embodiment=self.embodiment,
                                          steps=self.n_a, q=setting.q, mode=setting.mode, **extra))

    def refusal(self, setting: Setting, task: str, seed: int) -> str | None:
        """Why the policy refuses this setting (a ValueError on the first call), or None."""
        env, obs = self.start(task, seed, render=bool(self.policy.cameras))
        try:
            self.act(obs, setting, env)
        except ValueError as exc:
            return str(exc)
        return None

    def run(self, job: Job) -> dict:
        sees, shown = bool(self.policy.cameras), job.video is not None or job.rerun
        env, obs = self.start(job.task, job.seed, render=sees or shown)
        frames = [obs["images"]["side"]] if job.video else []
        trace = None
        if job.rerun:   # every camera, state, executed action and planned chunk, for the parent to record
            from dustdata.viz.rerun_log import RolloutTrace

            trace = RolloutTrace(f"{job.setting.mode}-q{job.setting.q}_{job.task}_{job.seed}", job.task, job.seed,
                                 job.setting.name)
            trace.observe(obs)
        steps, latencies, nfe, done, info = 0, [], 0, False, {"success": False}
        plans = []   # with `ensemble`: (the step it was planned at, chunk) of every plan still covering a step
        while not done:
            if self.noise == "episode":   # every plan of the episode from the same initial noise
                self.policy.reset(job.seed)
            t0 = time.perf_counter()
            chunk = self.act(obs, job.setting, env)
            latencies.append((time.perf_counter() - t0) * 1e3)
            nfe += self.policy.last_nfe
            if chunk.ndim != 2 or len(chunk) < self.h:
                raise EvalError(f"{job.task} seed {job.seed}: the policy returned actions of shape "
                                f"{tuple(chunk.shape)}, expected [{self.policy.chunk}, d_a]")
            if trace is not None:
                trace.plan(chunk)
            actions = chunk[:self.h]
            if self.ensemble is not None:
                plans = [(s, c) for s, c in plans if steps - s < len(c)] + [(steps, chunk)]
                actions = [ensembled(plans, steps + i, self.ensemble) for i in range(self.h)]
            for i, action in enumerate(actions):
                # frames are rendered only where someone looks: at the next plan, or for the video / recording
                obs, done, info = env.step(action, render=shown or (sees and i == self.h - 1))
                steps += 1
                if job.video:
                    frames.append(obs["images"]["side"])
                if trace is not None:
                    trace.act(action)
                    trace.observe(obs)
                if done:
                    break
        if job.video:
            write_video(Path(job.video), frames)
        record = {"setting": job.setting.name, "task": job.task, "seed_set": job.seed_set, "episode": job.episode,
                  "seed": job.seed, "success": bool(info["success"]), "steps": steps, "act_calls": len(latencies),
                  "nfe": nfe, "latency_ms": latencies}
        if trace is not None:
            record["rerun"] = trace.result(info["success"])
        return record


def ensembled(plans: list[tuple[int, np.ndarray]], t: int, m: float) -> np.ndarray:
    """ACT's temporal ensemble: the mean of every plan's action for step t (plans oldest first, each planned
    at its step s and covering s .. s + len - 1), weighted exp(-m i) for the i-th oldest."""
    preds = [c[t - s] for s, c in plans if 0 <= t - s < len(c)]
    w = np.exp(-m * np.arange(len(preds)))
    return (w[:, None] * np.stack(preds)).sum(0) / w.sum()


def write_video(path: Path, frames: list[np.ndarray]) -> None:
    import cv2

    from dustdata.sim.dustbench import RATE_HZ

    h, w = frames[0].shape[:2]
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")   # OpenCV picks the container by the suffix
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), RATE_HZ, (w, h))
    if not writer.isOpened():
        raise EvalError(f"{path}: OpenCV cannot write an mp4v video here")
    for frame in frames:
        writer.write(np.ascontiguousarray(frame[..., ::-1]))
    writer.release()
    os.replace(tmp, path)


_WORKER: Rollouts | None = None


def _init_worker(spec, expert_noise: float, weights: str, threads: int, args: tuple) -> None:
    global _WORKER
    os.environ["LP_NUM_THREADS"] = "1"               # before mujoco loads: W software renderers share the cores
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    _WORKER = Rollouts(load_policy(spec, expert_noise, weights), *args)


def _run_in_worker(job: Job) -> dict:
    return _WORKER.run(job)


# ----------------------------------------------------------------------------------- evaluation

def _check(tasks, embodiment, policy, exec_horizon, episodes, seeds, n_a, qs, workers, image_size) -> tuple[str, int]:
    from dustdata.sim.dustbench import CAMERAS, EMBODIMENTS, TASKS

    unknown = [t for t in tasks if t not in TASKS]
    if unknown or not tasks:
        raise EvalError(f"unknown task(s) {', '.join(unknown) or '(none)'}; DustBench has {', '.join(TASKS)}")
    acts_for = [e for e in policy.embodiments if e in EMBODIMENTS]
    if embodiment is None:
        if not acts_for:
            raise EvalError(f"the policy acts for {', '.join(policy.embodiments) or 'no embodiment'}, "
                            f"none of DustBench's ({', '.join(EMBODIMENTS)})")
        embodiment = acts_for[0]
    if embodiment not in EMBODIMENTS:
        raise EvalError(f"unknown embodiment {embodiment!r}; DustBench has {', '.join(EMBODIMENTS)}")
    if embodiment not in policy.embodiments:
        raise EvalError(f"the policy cannot act for {embodiment}; it acts for {', '.join(policy.embodiments)}")
    # a camera of the policy's layout that DustBench lacks (a human-video view) is padding, as in training;
    # a policy that sees none of DustBench's cameras would act blind
    if policy.cameras and not any(c in CAMERAS for c in policy.cameras):
        raise EvalError(f"the policy wants camera(s) {', '.join(policy.cameras)}; DustBench has {', '.join(CAMERAS)}")
    k = policy.chunk
    h = max(1, k // 2) if exec_horizon is None else exec_horizon
    if not 1 <= h <= k:
        raise EvalError(f"exec horizon {h} must be in 1..{k} (the policy's chunk length)")
    for what, value in (("episodes", episodes), ("n_a", n_a), ("workers", workers), *(("q", q) for q in qs)):
        if value < 1:
            raise EvalError(f"{what} must be >= 1, got {value}")
    if not seeds:
        raise EvalError("no seed sets given")
    if image_size < 16 or image_size % 2:
        raise EvalError(f"image size must be even and >= 16 (video encoders want even sizes), got {image_size}")
    return embodiment, h


def tally(records: list[dict]) -> dict:
    n, s = len(records), sum(r["success"] for r in records)
    return {"successes": s, "episodes": n, "rate": s / n, "ci95": list(wilson(s, n)),
            "mean_steps": float(np.mean([r["steps"] for r in records]))}


def summarize(setting: Setting, records: list[dict], latencies: list[float], tasks: list[str]) -> dict:
    from dustdata.sim.dustbench import CATEGORIES, TASKS

    categories = [c for c in CATEGORIES if any(TASKS[t] == c for t in tasks)]
    return {"name": setting.name, "mode": setting.mode, "q": setting.q, "skipped": None,
            "tasks": {t: tally([r for r in records if r["task"] == t]) for t in tasks},
            "categories": {c: tally([r for r in records if TASKS[r["task"]] == c]) for c in categories},
            "overall": tally(records),
            "latency_ms": {"mean": float(np.mean(latencies)), "p50": float(np.percentile(latencies, 50)),
                           "p95": float(np.percentile(latencies, 95))},
            "act_calls": len(latencies), "mean_nfe": sum(r["nfe"] for r in records) / len(latencies),
            "episodes": records}


def evaluate(policy_spec, *, tasks=None, embodiment: str | None = None, episodes: int = 10, seeds=(0,), n_a: int = 4,
             qs=(1,), zero_vision: bool = False, exec_horizon: int | None = None, workers: int = 1, out=None,
             video: int = 0, image_size: int = 96, expert_noise: float = DEFAULT_EXPERT_NOISE,
             weights: str = "auto", server: str | None = None, rerun=None, rerun_episodes: int = 4,
             ensemble: float | None = None, noise: str = "fresh", guidance: float = 1.0) -> dict:
    """Evaluate a policy (see resolve) on DustBench; write results.json/.md/.png (and videos) to `out`, and
    with `rerun` (a .rrd path) a rerun recording of the first `rerun_episodes` rollouts; `ensemble` M: ACT's
    temporal ensembling of overlapping chunks, `noise` "fresh" or "episode", `guidance` W: classifier-free
    guidance on the instruction (see the module's docstring)."""
    from dustdata.progress import progress
    from dustdata.sim.dustbench import TASKS

    tasks = list(dict.fromkeys(TASKS if tasks is None else tasks))
    seeds, qs = list(dict.fromkeys(seeds)), list(dict.fromkeys(qs))
    if weights not in WEIGHTS:
        raise EvalError(f"weights must be one of {', '.join(WEIGHTS)}, got {weights!r}")
    spec, ident = resolve(policy_spec, expert_noise)
    if server is not None:   # act through a running `dustdata serve` of this same checkpoint
        if not isinstance(spec, str) or spec == "expert":
            raise EvalError("--server evaluates a training run through its server: pass the run as well")
        if not server.startswith(("ws://", "wss://")):
            raise EvalError(f"--server {server!r}: expected ws://HOST:PORT")
        spec, ident["server"] = server, server
    policy = load_policy(spec, expert_noise, weights)
    if server is not None:
        served = policy.metadata.get("checkpoint")
        if served != Path(ident["checkpoint"]).name or policy.metadata.get("step") != ident["step"]:
            raise EvalError(f"{server} serves {policy.metadata.get('run')} ({served}), not {ident['checkpoint']}")
        ident["weights"] = policy.metadata.get("weights")
    elif isinstance(spec, str) and spec != "expert":
        ident["weights"] = "ema" if getattr(policy, "ema", False) else "raw"
    if noise not in NOISE:
        raise EvalError(f"noise must be one of {', '.join(NOISE)}, got {noise!r}")
    if not (math.isfinite(guidance) and guidance >= 0):
        raise EvalError(f"guidance W must be a finite number >= 0, got {guidance}")
    if server is not None:   # the server samples with its own --guidance
        served = policy.metadata.get("guidance", 1.0)
        if served != guidance:
            raise EvalError(f"{server} samples with guidance {served:g} (dustdata serve --guidance); pass --guidance "
                            f"{served:g}")
    elif guidance != 1:
        why = getattr(policy, "guidance_refusal", "the policy has no instruction tokens of its own to mask (the expert)")
        if why is not None:
            raise EvalError(f"guidance {guidance:g}: {why}")
    if ensemble is not None:
        if not (math.isfinite(ensemble) and ensemble >= 0):
            raise EvalError(f"ensemble weight M must be a finite number >= 0, got {ensemble}")
        exec_horizon = 1 if exec_horizon is None else exec_horizon   # ACT re-plans every step
    embodiment, h = _check(tasks, embodiment, policy, exec_horizon, episodes, seeds, n_a, qs, workers, image_size)
    out = Path(out) if out is not None else default_out(policy_spec)
    (out / "videos" if video else out).mkdir(parents=True, exist_ok=True)
    if rerun is not None:   # refused before the rollouts, not after them
        from dustdata.viz import RecordingError
        from dustdata.viz.rerun_log import check_target

        if rerun_episodes < 1:
            raise EvalError(f"rerun episodes must be >= 1, got {rerun_episodes}")
        try:
            check_target(rerun)
        except RecordingError as exc:
            raise EvalError(str(exc)) from None

    main = Rollouts(policy, embodiment, image_size, n_a, h, ensemble, noise, guidance)
    settings = [Setting("joint", q) for q in qs] + ([Setting("zero_vision", 1)] if zero_vision else [])
    first_seed = episode_seed(seeds[0], tasks[0], 0)
    skipped = {s: why for s in settings if (why := main.refusal(s, tasks[0], first_seed)) is not None}
    if len(skipped) == len(settings):   # then it is the call, not a setting, that is wrong
        raise EvalError(f"the policy refuses every setting: {next(iter(skipped.values()))}")
    # Episode order puts the tasks innermost, so the first --video rollouts show different tasks.
    jobs = [Job(s, t, ss, e, episode_seed(ss, t, e), None)
            for s in settings if s not in skipped for ss in seeds for e in range(episodes) for t in tasks]
    jobs[:video] = [replace(j, video=str(out / "videos" / f"{j.setting.mode}-q{j.setting.q}_{j.task}_{j.seed}.mp4"))
                    for j in jobs[:video]]
    if rerun is not None:   # the recorded jobs return their traces (from any worker); this process writes them
        jobs[:rerun_episodes] = [replace(j, rerun=True) for j in jobs[:rerun_episodes]]

    results = []
    with progress(f"evaluating on {embodiment}", total=len(jobs), unit="episodes") as bar:
        if workers == 1:
            for job in jobs:
                results.append(main.run(job))
                bar.advance()
        else:
            import multiprocessing

            threads = max(1, (os.cpu_count() or 1) // workers)
            initargs = (spec, expert_noise, weights, threads, (embodiment, image_size, n_a, h, ensemble, noise, guidance))
            # spawned, not forked: each worker makes its own GL context and loads the policy once
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=_init_worker, initargs=initargs) as pool:
                for future in as_completed([pool.submit(_run_in_worker, job) for job in jobs]):
                    results.append(future.result())
                    bar.advance()
    rank = {(j.setting.name, j.task, j.seed_set, j.episode): i for i, j in enumerate(jobs)}
    results.sort(key=lambda r: rank[(r["setting"], r["task"], r["seed_set"], r["episode"])])
    traces = [r.pop("rerun") for r in results if "rerun" in r]   # in episode order, whatever the workers

    rows = []
    for s in settings:
        if s in skipped:
            rows.append({"name": s.name, "mode": s.mode, "q": s.q, "skipped": skipped[s]})
            continue
        mine = [r for r in results if r["setting"] == s.name]
        latencies = [ms for r in mine for ms in r["latency_ms"]]
        records = [{**r, "latency_ms": float(np.mean(r["latency_ms"]))} for r in mine]
        rows.append(summarize(s, records, latencies, tasks))
    report = {"config": {"bench": "dustbench", "embodiment": embodiment, "tasks": tasks, "episodes": episodes,
                         "seeds": seeds, "n_a": n_a, "qs": qs, "zero_vision": zero_vision, "chunk": policy.chunk,
                         "exec_horizon": h, "ensemble": ensemble, "noise": noise, "guidance": guidance,
                         "image_size": image_size,
                         "workers": workers, "video": video},
              "policy": ident, "settings": rows}
    if rerun is not None:
        from dustdata.sim.dustbench import RATE_HZ
        from dustdata.viz.rerun_log import write_rollouts

        report["rerun"] = write_rollouts(rerun, traces, embodiment=embodiment, rate_hz=RATE_HZ,
                                         policy=str(ident["spec"]))
    write_outputs(out, report)
    return report


# -------------------------------------------------------------------------------------- outputs

def _cell(entry: dict) -> str:
    lo, hi = entry["ci95"]
    return f"{100 * entry['rate']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def markdown(report: dict) -> str:
    from dustdata.sim.dustbench import CATEGORIES, TASKS

    c = report["config"]
    tasks = c["tasks"]
    categories = [cat for cat in CATEGORIES if any(TASKS[t] == cat for t in tasks)]
    per_task = c["episodes"] * len(c["seeds"])
    head = ["setting", *tasks, *categories, "average", "ms/call"]
    lines = [f"DustBench, {c['embodiment']}, policy {report['policy']['spec']}: success rate % [95% Wilson "
             f"interval], {per_task} episodes per task; N_A={c['n_a']}, chunk {c['chunk']}, "
             f"exec horizon {c['exec_horizon']}"
             + (f", chunks ensembled (M = {c['ensemble']:g})" if c.get("ensemble") is not None else "")
             + (", one noise per episode" if c.get("noise") == "episode" else "")
             + (f", guidance W = {c['guidance']:g}" if c.get("guidance", 1) != 1 else "") + ".", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in report["settings"]:
        if row["skipped"] is not None:
            cells = [f"skipped: {row['skipped']}"] + [""] * (len(head) - 2)
        else:
            cells = ([_cell(row["tasks"][t]) for t in tasks] + [_cell(row["categories"][cat]) for cat in categories]
                     + [_cell(row["overall"]), f"{row['latency_ms']['mean']:.2f}"])
        lines.append("| " + " | ".join([row["name"], *cells]) + " |")
    return "\n".join(lines) + "\n"


def chart(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in report["settings"] if r["skipped"] is None]
    groups = [*rows[0]["categories"], "average"] if rows else ["average"]
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(groups), 3.6))
    width = 0.8 / max(1, len(rows))
    for i, row in enumerate(rows):
        entries = [*row["categories"].values(), row["overall"]]
        rate = np.array([100 * e["rate"] for e in entries])
        lo, hi = (np.array([100 * e["ci95"][j] for e in entries]) for j in (0, 1))
        x = np.arange(len(groups)) + (i - (len(rows) - 1) / 2) * width
        ax.bar(x, rate, width, yerr=np.maximum(0, [rate - lo, hi - rate]), capsize=3, label=row["name"])
    ax.set_xticks(np.arange(len(groups)), groups)
    ax.set_ylim(0, 119)   # headroom for the legend above the 100% bars
    ax.set_ylabel("success rate % (95% CI)")
    c = report["config"]
    ax.set_title(f"DustBench {c['embodiment']}: {report['policy']['spec']}", fontsize=9)
    if rows:
        ax.legend(fontsize=8, ncol=len(rows), loc="upper center")
    fig.tight_layout()
    fig.savefig(path, format="png", dpi=120)
    plt.close(fig)


def write_outputs(out: Path, report: dict) -> None:
    for name, text in (("results.json", json.dumps(report, indent=1) + "\n"), ("results.md", markdown(report))):
        tmp = out / f".{name}.tmp"
        tmp.write_text(text)
        os.replace(tmp, out / name)
    tmp = out / ".results.png.tmp"
    chart(report, tmp)
    os.replace(tmp, out / "results.png")


# ------------------------------------------------------------------------------------------ CLI

def _ints(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _seeds(text: str) -> list[int]:
    """--seeds: a count N (seed sets 0..N-1) or, with a comma, the seed sets themselves ("1," is set 1 alone)."""
    values = _ints(text)
    if not values or any(v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected N (seed sets 0..N-1) or a comma list of seed sets >= 0, got {text!r}")
    if "," in text:
        return values
    if values[0] < 1:   # a count of 0 would run nothing
        raise argparse.ArgumentTypeError(f"{text!r}: N counts seed sets and must be >= 1; seed set 0 alone is "
                                         "--seeds 1 (or the list --seeds 0,)")
    return list(range(values[0]))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dustdata eval", formatter_class=argparse.RawDescriptionHelpFormatter,
                                description=__doc__, epilog="writes OUT/results.json (per setting: per task, "
                                "category and overall successes, rate and 95% Wilson interval; latency per act "
                                "call; every episode), OUT/results.md (the table it prints), OUT/results.png")
    p.add_argument("run", metavar="RUN_DIR", help="a training run (its latest checkpoint), a ckpt-XXXXXXX folder, "
                   "or `expert` (the scripted expert, which reads the simulator: the harness's upper bound)")
    p.add_argument("--bench", choices=["dustbench"], default="dustbench")
    p.add_argument("--embodiment", default=None, help="default: the policy's first DustBench embodiment")
    p.add_argument("--tasks", default="all", help="comma-separated tasks, or all (default)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per task per seed set (default %(default)s)")
    p.add_argument("--seeds", type=_seeds, default=[0], metavar="S",
                   help="N: the first N seed sets, 0..N-1 (`--seeds 2` is sets 0 and 1); with a comma, the seed sets "
                        "themselves (`--seeds 1,` is set 1 alone; `--seeds 3,4`) (default: set 0)")
    p.add_argument("--n-a", type=int, default=4, help="N_A, action denoising steps (default %(default)s)")
    p.add_argument("--q", type=_ints, default=[1], metavar="Q[,Q...]",
                   help="vision steps per action step, N_o = q N_A; each value is a row (default 1). "
                        "Baselines take only q=1: other values are recorded as skipped")
    p.add_argument("--zero-vision", action="store_true", help="add a row sampled without vision denoising")
    p.add_argument("--exec-horizon", type=int, default=None, metavar="H",
                   help="actions of each chunk executed open-loop before re-planning (default: k // 2)")
    p.add_argument("--ensemble", type=float, default=None, metavar="M",
                   help="ACT's temporal ensembling: execute the exp(-M i)-weighted mean of every overlapping "
                        "chunk's action for the step (i = 0 the oldest plan; 0: a plain mean); re-plans every "
                        "step unless --exec-horizon is given (default: off)")
    p.add_argument("--noise", choices=list(NOISE), default="fresh",
                   help="each act call's initial denoising noise: fresh (default) or the same for every call of "
                        "an episode (consecutive plans then tend to commit to the same mode)")
    p.add_argument("--guidance", type=float, default=1.0, metavar="W",
                   help="classifier-free guidance on the instruction: each velocity v_free + W (v_cond - v_free), "
                        "v_free with the instruction's tokens masked (a run trained with instruction_dropout > 0; "
                        "two model evaluations per step). 1: off (default)")
    p.add_argument("--workers", type=int, default=1, help="processes, each loading the policy once (default 1); "
                   "results do not depend on it")
    p.add_argument("--out", default=None, help="default: RUN_DIR/eval (for a checkpoint folder: its run's "
                   "eval/ckpt-XXXXXXX), or ./eval-expert")
    p.add_argument("--video", type=int, default=0, metavar="N", help="MP4 (side camera) of the first N rollouts")
    p.add_argument("--rerun", default=None, metavar="OUT.rrd",
                   help="a rerun recording of the first --rerun-episodes rollouts: every camera, state and executed "
                        "action per dim, the chunk planned at each re-plan, success; open it with `rerun OUT.rrd`")
    p.add_argument("--rerun-episodes", type=int, default=4, metavar="N",
                   help="rollouts --rerun records (default %(default)s)")
    p.add_argument("--image-size", type=int, default=96, help="camera images are N x N (default %(default)s)")
    p.add_argument("--server", default=None, metavar="ws://HOST:PORT",
                   help="act through a running `dustdata serve` of RUN instead of in-process (its latency column "
                   "is then the round trip)")
    p.add_argument("--weights", choices=list(WEIGHTS), default="auto",
                   help="a run's weights: its EMA (when it kept one: auto, the default), ema, or raw")
    p.add_argument("--expert-noise", type=float, default=DEFAULT_EXPERT_NOISE,
                   help="action noise of `expert`, m (default %(default)s)")
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    from dustdata.sim.dustbench import TASKS

    tasks = list(TASKS) if args.tasks == "all" else [t for t in args.tasks.split(",") if t]
    try:
        report = evaluate(args.run, tasks=tasks, embodiment=args.embodiment, episodes=args.episodes,
                          seeds=args.seeds, n_a=args.n_a, qs=args.q, zero_vision=args.zero_vision,
                          exec_horizon=args.exec_horizon, workers=args.workers, out=args.out, video=args.video,
                          image_size=args.image_size, expert_noise=args.expert_noise, weights=args.weights,
                          server=args.server, rerun=args.rerun, rerun_episodes=args.rerun_episodes,
                          ensemble=args.ensemble, noise=args.noise, guidance=args.guidance)
    except EvalError as exc:
        print(f"dustdata eval: error: {exc}", file=sys.stderr)
        return 2
    print(markdown(report), end="")
    if "rerun" in report:
        print(f"wrote {report['rerun']['path']} ({len(report['rerun']['episodes'])} rollouts); "
              f"open it with: rerun {report['rerun']['path']}")
    return 0
