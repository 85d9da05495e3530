"""The paper's claims in miniature on DustBench; results into bench/REPRODUCTION.md, every number computed here.

  python bench/reproduce.py [--out DIR] [--base CONFIG] [--seeds 3] [--steps N] [--episodes 30] [--rows ...]

Every row trains the recipe of --base (default: the demo's run, pipelines/configs/demo_joint.toml; its data
entries and init_from are replaced by each row's), with the same data and training budget (steps, batch, preset)
for every row. Where the base draws an entry's first steps again (a `starts` entry), every row's entry of a dataset
with actions gets its own twin at the same weight. `--base bench/configs/joint_v1.toml` trains the recipe of the
reproduction before 2026-12-22. Each row is trained with --seeds seeds; success rates are the mean over seeds
with a 95% t-interval. Resumable: a finished run or evaluation is skipped, so the tables accumulate over several
invocations, and REPRODUCTION.md is rewritten after every row of every seed with what has finished of every row
under OUT (the rows not asked for too, as they stand); `--report-only` gathers every finished run under OUT without
training or evaluating anything.

The report opens with the paper's claims (CLAIMS below): each a difference between two rows that the paper says is
positive, paired by training seed, with its 95% t-interval and a verdict: reproduced (every interval of the claim
above 0), contradicted (one below 0) or unresolved. With 3 seeds the interval's half-width is ~4.3 / sqrt(3) of the
seeds' spread: a claim still unresolved there wants --seeds 5.

Rows (paper tables in brackets):
  main        dust vs groot_dit vs flare, trained on the robot demos                 [Tables 1-3]
  ablation    dit_decoupled and mmdit_joint vs dust                                  [Table 6a]
  scaling     dust: asynchronous N_o in {4, 16, 32} at N_A = 4 vs synchronous N_A = N_o  [Table 4, appendix]
  pretrain    video pretraining then few demos vs the few demos alone                [Table 5b]
  joint       robot + the second embodiment (arm) + human hands vs robot alone       [Table 5a]
  joint_matched  (a diagnostic of row 5) the same at matched robot samples: robot alone at
              half the steps, the joint mixture at twice the steps
  zero_vision zero vision denoising steps vs the default                             [appendix]
  noise_mse   action MSE given the true future embedding plus noise 0..1            [appendix]
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipelines.demo import FULL, QUICK, ROBOT, Source, prepare, sources  # noqa: E402

BASE = REPO / "pipelines" / "configs" / "demo_joint.toml"   # every row's base: the demo's recipe

ROWS = ("main", "ablation", "scaling", "pretrain", "joint", "joint_matched", "zero_vision", "noise_mse")
FEW = 5                                    # demos per task for the few-demo rows
T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228]   # t quantiles, df 1..10
NOISE_LEVELS = (0.0, 0.05, 0.1, 0.2, 0.5, 1.0)
# the datasets each row trains or measures on: a run of some rows records, converts and embeds only theirs
ROW_SOURCES = {"main": ("robot",), "ablation": ("robot",), "scaling": ("robot",), "zero_vision": ("robot",),
               "pretrain": ("video", "robot_few"), "joint": ("robot", "arm", "human"),
               "joint_matched": ("robot", "arm", "human"), "noise_mse": ("robot", "robot_few")}


@functools.lru_cache(maxsize=None)   # a run is evaluated by several rows; its metrics are read once
def final_action_loss(run: Path, fraction: float = 0.2) -> float | None:
    """The mean logged action flow loss over the last `fraction` of a run's steps (per-batch values)."""
    path = run / "metrics.jsonl"
    if not path.exists():
        return None
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if "loss_action" in r]
    tail = rows[-max(1, int(len(rows) * fraction)):] if rows else []
    return float(np.mean([r["loss_action"] for r in tail])) if tail else None


def t95(values: list[float]) -> tuple[float, float]:
    """Mean and the half-width of a 95% t-interval (0 for a single value)."""
    v = np.asarray(values, float)
    if len(v) < 2:
        return float(v.mean()), 0.0
    return float(v.mean()), float(T975[min(len(v) - 1, len(T975)) - 1] * v.std(ddof=1) / math.sqrt(len(v)))


class Repro:
    def __init__(self, out: Path, seeds: int, steps: int | None, episodes: int, workers: int, quick: bool = False,
                 collect: bool = False, base: Path = BASE):
        self.out, self.seeds, self.episodes, self.workers = out, list(range(seeds)), episodes, workers
        self.collect = collect   # only gather what earlier runs finished: no data, training or evaluation
        self.sizes = QUICK if quick else FULL
        self.base = tomllib.loads(base.read_text())
        # the base's first-steps entry, if any: each row's entries with actions get one of theirs
        self.starts = next((int(d["starts"]) for d in self.base.get("data", []) if d.get("starts")), 0)
        self.base = {k: v for k, v in self.base.items() if k not in ("data", "init_from", "out")}
        self.steps = steps or self.base["steps"]
        if quick:
            self.base.update(preset="tiny", batch_size=8, num_workers=1)

    def entries(self, *mix: tuple[Path, float], actions: bool = True) -> list[dict]:
        """A row's mixture: (dataset, weight) -> data entries, each with its first-steps twin (the base's `starts`)
        at the same weight where it has actions."""
        twin = self.starts and actions
        return [e for path, w in mix for e in ({"path": str(path), "weight": w},
                                                *([{"path": str(path), "starts": self.starts, "weight": w}] if twin else []))]

    def data(self, rows: list[str]) -> dict[str, Path]:
        """The embedded dataset of each source the rows use (ROW_SOURCES), recorded and embedded where missing."""
        s = self.sizes
        srcs = {**sources(s), "robot_few": Source("mcap", ROBOT, min(FEW, s.robot_episodes), 30_000),
                "arm": Source("mcap", "dustbench_arm", s.robot_episodes, 40_000)}
        srcs = {name: src for name, src in srcs.items() if any(name in ROW_SOURCES[r] for r in rows)}
        if self.collect:
            return {name: self.out / "data" / name for name in srcs}
        return prepare(self.out, s, srcs)

    def train(self, name: str, seed: int, data: list[dict], model: str = "dust", stage: str = "finetune",
              init_from: str | None = "", steps: int | None = None) -> Path | None:
        """The finished run (None: collecting and it is not finished, or its init_from is not).
        steps: of this run (default --steps)."""
        from pipelines.config import load
        from pipelines.train import Trainer

        run = self.out / "runs" / f"{name}-s{seed}"
        if (run / "summary.json").exists():
            return run
        if self.collect or init_from is None:
            return None
        cfg = load(base={**self.base, "out": str(run), "model": model, "stage": stage, "init_from": init_from,
                         "steps": steps or self.steps, "seed": seed, "data": data, "log_every": 100})
        print(f"\n== train {run.name}: {model}, {stage}, {steps or self.steps} steps", flush=True)
        Trainer(cfg, resume=True).fit()
        return run

    def eval(self, run: Path | None, tag: str, n_a: int = 4, q: int = 1, zero_vision: bool = False) -> dict | None:
        from pipelines.evaluate import evaluate

        if run is None:
            return None
        out = self.out / "eval" / run.name / tag
        if not (out / "results.json").exists():
            if self.collect:
                return None
            print(f"\n== eval {run.name} {tag}", flush=True)
            evaluate(run, tasks=self.sizes.tasks, embodiment=ROBOT, episodes=self.episodes, seeds=(0,), n_a=n_a, qs=(q,),
                     zero_vision=zero_vision, workers=self.workers, out=out)
        results = json.loads((out / "results.json").read_text())
        row = results["settings"][-1]   # the zero-vision row comes after the joint one
        return {"overall": row["overall"]["rate"], **{c: v["rate"] for c, v in row["categories"].items()},
                "latency_ms": row["latency_ms"]["mean"], "nfe": row["mean_nfe"],
                "train_action_loss": final_action_loss(run)}

    def noise_mse(self, run: Path | None, held_out: Path) -> dict | None:
        """Inverse dynamics on held-out batches: the true future, mixed with noise, held clean (tau_o = 1)."""
        import torch

        from dust_model import DustConfig, build
        from pipelines import checkpoint
        from pipelines.config import TrainConfig
        from pipelines.data import make_loader
        from pipelines.train import mixture_spec

        if run is None:
            return None
        path = self.out / "eval" / run.name / "noise_mse.json"
        if path.exists():
            return json.loads(path.read_text())
        if self.collect:
            return None
        ckpt = checkpoint.resolve(run)
        meta = checkpoint.load_meta(ckpt)
        model = build(meta["model"], DustConfig.from_dict(meta["model_config"])).eval()
        model.load_state_dict(checkpoint.load_weights(ckpt))
        cfg = TrainConfig(**meta["config"])   # the run's own layout: its frames, pixels, chunk frame and trim
        cfg.frame_shift = 0                    # held-out frames as the policy sees them, not augmented
        if cfg.action_frame == "relative":
            from diagnose import ensure_relative_stats

            ensure_relative_stats(held_out)
        spec = mixture_spec(cfg, [{"path": str(held_out)}])
        batches = [b for _, b in zip(range(8), make_loader(spec, 64, num_workers=0, seed=123))]
        out = {}
        for level in NOISE_LEVELS:
            err, n = 0.0, 0
            for i, b in enumerate(batches):
                g = torch.Generator().manual_seed(i)
                noisy = dict(b, future=(1 - level) * b["future"] + level * torch.randn(b["future"].shape, generator=g))
                pred = model.sample(noisy, steps=4, mode="inverse", generator=g)["action"]
                m = b["action_mask"].float()
                err, n = err + float(((pred - b["action"]) ** 2 * m).sum()), n + float(m.sum())
            out[str(level)] = err / n
        path.write_text(json.dumps(out, indent=1))
        return out

    def run(self, rows: list[str], on_progress=lambda res: None) -> dict:
        """Seeds outermost, so the first seed covers every row first; on_progress(res) after each row.

        A seed enters a table only with every entry of that table, so a table's rows share their seeds.
        """
        data = self.data(rows)
        robot = self.entries((data["robot"], 1.0)) if "robot" in data else []
        few = self.entries((data["robot_few"], 1.0)) if "robot_few" in data else []
        res: dict = {r: {} for r in rows}

        def add(row: str, entries: dict) -> None:
            if all(v is not None for v in entries.values()):
                for name, value in entries.items():   # each entry knows its seed: the claims pair rows by it
                    res[row].setdefault(name, []).append({**value, "seed": seed})
            on_progress(res)

        for seed in self.seeds:
            dust = self.train("dust-robot", seed, robot) if robot else None   # every row but pretrain's
            for row, others in (("main", ("groot_dit", "flare")), ("ablation", ("dit_decoupled", "mmdit_joint"))):
                if row in rows:
                    add(row, {"dust": self.eval(dust, "default"),
                              **{m: self.eval(self.train(f"{m}-robot", seed, robot, model=m), "default")
                                 for m in others}})
            if "scaling" in rows:   # at N_o = 4 both are the default setting (N_A = 4, q = 1): evaluated once
                add("scaling", {name: value for n_o in (4, 16, 32) for name, value in (
                    (f"async N_A=4 N_o={n_o}", self.eval(dust, "default" if n_o == 4 else f"async-{n_o}",
                                                         n_a=4, q=n_o // 4)),
                    (f"sync N_A=N_o={n_o}", self.eval(dust, "default" if n_o == 4 else f"sync-{n_o}",
                                                      n_a=n_o, q=1)))})
            if "zero_vision" in rows:
                add("zero_vision", {"default (4 vision steps)": self.eval(dust, "default"),
                                    "zero vision steps": self.eval(dust, "zero-vision", zero_vision=True)})
            if "pretrain" in rows:
                pre = self.train("pretrain-video", seed, self.entries((data["video"], 1.0), actions=False),
                                 stage="pretrain")
                add("pretrain", {
                    "video pretrain + few demos":
                        self.eval(self.train("dust-few-pretrained", seed, few, init_from=pre and str(pre)), "default"),
                    "few demos alone": self.eval(self.train("dust-few", seed, few), "default")})
            # the robot is half of each batch
            mix = (self.entries((data["robot"], 2.0), (data["arm"], 1.0), (data["human"], 1.0))
                   if "arm" in data else [])
            if "joint" in rows:
                add("joint", {"robot alone": self.eval(dust, "default"),
                              "robot + arm + human": self.eval(self.train("dust-joint", seed, mix), "default")})
            if "joint_matched" in rows:
                half, full = self.steps // 2 * self.base["batch_size"], self.steps * self.base["batch_size"]
                add("joint_matched", {
                    f"robot alone, {self.steps // 2} steps ({half} robot samples)":
                        self.eval(self.train("dust-robot-half", seed, robot, steps=self.steps // 2), "default"),
                    f"robot + arm + human, {self.steps} steps ({half} robot samples)":
                        self.eval(self.train("dust-joint", seed, mix), "default"),
                    f"robot alone, {self.steps} steps ({full} robot samples)": self.eval(dust, "default"),
                    f"robot + arm + human, {2 * self.steps} steps ({full} robot samples)":
                        self.eval(self.train("dust-joint-double", seed, mix, steps=2 * self.steps), "default")})
            if "noise_mse" in rows:
                add("noise_mse", {"dust": self.noise_mse(dust, data["robot_few"])})
        return res


# The paper's claims, each a set of differences a - b that it says are positive (success points, or the action
# error's rise). (row, entry, metric) of a and of b; `overall` is closed-loop success, a noise level is noise_mse's.
CLAIMS = (
    ("DUST beats the GR00T-style DiT and FLARE (Tables 1-3)",
     ((("main", "dust", "overall"), ("main", "groot_dit", "overall")),
      (("main", "dust", "overall"), ("main", "flare", "overall")))),
    ("Both design elements count: DUST beats the decoupled-stream DiT and the MMDiT with one noise level (Table 6a)",
     ((("ablation", "dust", "overall"), ("ablation", "dit_decoupled", "overall")),
      (("ablation", "dust", "overall"), ("ablation", "mmdit_joint", "overall")))),
    ("More vision denoising steps help: asynchronous N_o = 32 beats N_o = 4 (Table 4)",
     ((("scaling", "async N_A=4 N_o=32", "overall"), ("scaling", "async N_A=4 N_o=4", "overall")),)),
    ("Video pretraining helps the few-demo policy (Table 5b)",
     ((("pretrain", "video pretrain + few demos", "overall"), ("pretrain", "few demos alone", "overall")),)),
    ("Joint training with the second embodiment and human hands helps (Table 5a)",
     ((("joint", "robot + arm + human", "overall"), ("joint", "robot alone", "overall")),)),
    ("With zero vision denoising steps DUST still beats the GR00T-style DiT (appendix)",
     ((("zero_vision", "zero vision steps", "overall"), ("main", "groot_dit", "overall")),)),
    ("The action error rises with the noise on the true future embedding (appendix)",
     ((("noise_mse", "dust", "1.0"), ("noise_mse", "dust", "0.0")),)),
)


def paired_difference(res: dict, a: tuple[str, str, str], b: tuple[str, str, str]) -> dict:
    """a - b over the seeds both have: n, the mean, and the 95% t-interval's ends lo and hi (None before two seeds;
    the mean None with no seed)."""
    def by_seed(row: str, name: str, metric: str) -> dict:
        return {e["seed"]: e[metric] for e in res.get(row, {}).get(name, []) if metric in e and "seed" in e}

    va, vb = by_seed(*a), by_seed(*b)
    diffs = [va[s] - vb[s] for s in sorted(set(va) & set(vb))]
    if len(diffs) < 2:
        return {"n": len(diffs), "mean": float(np.mean(diffs)) if diffs else None, "lo": None, "hi": None}
    m, h = t95(diffs)
    return {"n": len(diffs), "mean": m, "lo": m - h, "hi": m + h}


def verdict(diffs: list[dict]) -> str:
    """reproduced: every difference's interval above 0; contradicted: one below 0; else unresolved."""
    if any(d["hi"] is not None and d["hi"] < 0 for d in diffs):
        return "contradicted"
    if diffs and all(d["lo"] is not None and d["lo"] > 0 for d in diffs):
        return "reproduced"
    return "unresolved"


def claims(res: dict) -> list[dict]:
    out = []
    for text, comparisons in CLAIMS:
        diffs = [{"a": a, "b": b, **paired_difference(res, a, b)} for a, b in comparisons]
        out.append({"claim": text, "verdict": verdict(diffs), "differences": diffs})
    return out


def claims_markdown(res: dict) -> list[str]:
    lines = ["## The paper's claims", "",
             "Each claim is one or more differences a - b that the paper says are positive, paired by training seed "
             "(the seeds both rows finished), with a 95% t-interval over those seeds: success in points, the noise "
             "claim in MSE. **reproduced**: every interval of the claim lies above 0; **contradicted**: one lies below "
             "0; **unresolved**: otherwise (or fewer than two seeds).", "",
             "| # | claim | a - b | n | difference [95% CI] | verdict |", "|---|---|---|---|---|---|"]
    for i, c in enumerate(claims(res), 1):
        for j, d in enumerate(c["differences"]):
            mse = d["a"][0] == "noise_mse"
            scale, fmt = (1.0, "{:+.4f}") if mse else (100.0, "{:+.1f}")
            if d["mean"] is None:
                cell = "-"
            elif d["lo"] is None:
                cell = fmt.format(scale * d["mean"]) + " (one seed)"
            else:
                cell = fmt.format(scale * d["mean"]) + f" [{fmt.format(scale * d['lo'])}, {fmt.format(scale * d['hi'])}]"
            name = (f"noise {d['a'][2]} - {d['b'][2]}" if mse
                    else f"{d['a'][1]} - {d['b'][1]}" + (f" ({d['b'][0]})" if d["a"][0] != d["b"][0] else ""))
            lines.append(f"| {i if j == 0 else ''} | {c['claim'] if j == 0 else ''} | {name} | {d['n']} | {cell} | "
                         f"{('**' + c['verdict'] + '**') if j == 0 else ''} |")
    return lines + [""]


def markdown(res: dict, meta: dict) -> str:
    lines = ["# DustBench reproduction of the paper's claims", "",
             f"Written by `bench/reproduce.py` on {time.strftime('%Y-%m-%d')} ({meta['cpu']}); every number below "
             f"comes from its runs. Training: the recipe of `{meta['base']}` (every row's mixture with its entries' "
             f"first-steps twins where the recipe has one), preset `{meta['preset']}`, {meta['steps']} steps, "
             f"batch {meta['batch']}, "
             f"lr {meta['lr']}, the same data "
             f"for every row of a table; evaluation: {meta['episodes']} episodes per task x {meta['tasks']} tasks of "
             f"`dustbench_cartesian`, N_A = 4, exec horizon 4. Cells: mean success (%) over seeds "
             f"[95% t-interval half-width, shown from 2 seeds on], n = number of seeds finished; train action loss: "
             f"the mean logged action flow-matching loss over the last 20% of training steps. "
             f"What these figures do and do not show, and the probes behind that reading: bench/RESULTS.md, "
             f"\"DustBench reproduction: reading the figures\".", "", *claims_markdown(res)]
    titles = {"main": "1. DUST vs GR00T-style DiT vs FLARE (paper Tables 1-3)",
              "ablation": "2. Ablations (paper Table 6a)",
              "scaling": "3. Test-time scaling: asynchronous vs synchronous (paper Table 4 and appendix)",
              "pretrain": f"4. Video pretraining, then {FEW} demos per task (paper Table 5b)",
              "joint": "5. Joint training with the second embodiment and human hands (paper Table 5a)",
              "joint_matched": "5b. Row 5 at matched robot samples (a diagnostic, not a paper table)",
              "zero_vision": "6. Zero vision denoising steps (appendix)"}
    notes = {"joint_matched": "The robot is half of each joint batch, so row 5's joint run saw half the robot "
                              "samples of the robot-alone run. Here each joint run is set beside a robot-alone run "
                              "that saw as many robot samples; the step counts differ, and a joint run's train "
                              "action loss averages over its three embodiments "
                              "(`bench/probe_embodiment_loss.py` splits it)."}
    for row, title in titles.items():
        if not res.get(row):
            continue
        cols = ["overall", "pick_place", "open_close", "other"]
        lines += [f"## {title}", "", *([notes[row], ""] if row in notes else []),
                  "| | n | " + " | ".join(cols) + " | ms/call | nfe | train action loss |",
                  "|---|---|" + "---|" * (len(cols) + 3)]
        for name, evals in res[row].items():
            cells = []
            for c in cols:
                if any(c not in e for e in evals):   # a category outside the evaluated tasks
                    cells.append("-")
                    continue
                m, h = t95([e[c] for e in evals])
                cells.append(f"{100 * m:.1f}" + (f" [±{100 * h:.1f}]" if len(evals) > 1 else ""))
            losses = [e["train_action_loss"] for e in evals if e.get("train_action_loss") is not None]
            loss = f"{np.mean(losses):.4f}" if losses else "-"
            lines.append(f"| {name} | {len(evals)} | " + " | ".join(cells) +
                         f" | {np.mean([e['latency_ms'] for e in evals]):.1f} | {np.mean([e['nfe'] for e in evals]):.0f}"
                         f" | {loss} |")
        lines.append("")
    if res.get("noise_mse"):
        evals = res["noise_mse"]["dust"]
        lines += ["## 7. Action MSE given the true future embedding plus noise (appendix)", "",
                  "Inverse-dynamics sampling (tau_o = 1 held) on held-out demos; future = (1 - level) x true + "
                  "level x noise; MSE of the normalized actions over real dims and steps.", "",
                  "| noise level | n | MSE |", "|---|---|---|"]
        for level in NOISE_LEVELS:
            m, h = t95([e[str(level)] for e in evals])
            lines.append(f"| {level} | {len(evals)} | {m:.4f}" + (f" [±{h:.4f}]" if len(evals) > 1 else "") + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=None,
                   help="runs and data (default out/reproduce-<the base's name>; `--out out/demo` reuses the demo's "
                        "recorded data)")
    p.add_argument("--base", type=Path, default=BASE,
                   help="the training config every row starts from (default %(default)s)")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--steps", type=int, default=None, help="per run (default: the base's)")
    p.add_argument("--episodes", type=int, default=30,
                   help="per task and seed (default %(default)s: with 3 seeds, 540 episodes a row)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--rows", default=",".join(ROWS), help="comma-separated subset of " + ", ".join(ROWS))
    p.add_argument("--report", type=Path, default=REPO / "bench" / "REPRODUCTION.md")
    p.add_argument("--quick", action="store_true", help="tiny data and model: a smoke test of the script")
    p.add_argument("--report-only", action="store_true",
                   help="collect the finished runs and evaluations under OUT (training or evaluating nothing) "
                        "and rewrite OUT/results.json and the report")
    args = p.parse_args(argv)
    rows = args.rows.split(",")
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        p.error(f"unknown rows {', '.join(unknown)}; choose from {', '.join(ROWS)}")
    sys.path.insert(0, str(REPO / "bench"))
    from report import cpu_model

    args.out = args.out or REPO / "out" / f"reproduce-{args.base.stem}"
    meta = {"cpu": cpu_model(), "base": str(args.base.resolve().relative_to(REPO)) if args.base.resolve().is_relative_to(REPO)
            else str(args.base), "episodes": args.episodes,
            "tasks": len((QUICK if args.quick else FULL).tasks)}

    others = [r for r in ROWS if r not in rows]

    def write(res: dict) -> None:
        # the report is of all of OUT: the rows this invocation does not run enter with what has finished of them
        # (gathered again at every write, so an invocation running other rows beside this one is counted too)
        if others:
            res = {**Repro(args.out, args.seeds, args.steps, args.episodes, args.workers, args.quick, True,
                           args.base).run(others), **res}
        args.report.write_text(markdown(res, meta))
        (args.out / "results.json").write_text(json.dumps(res, indent=1))
        print(f"\nwrote {args.report}", flush=True)

    args.out.mkdir(parents=True, exist_ok=True)
    repro = Repro(args.out, args.seeds, args.steps, args.episodes, args.workers, args.quick, args.report_only, args.base)
    meta.update(preset=repro.base["preset"], batch=repro.base["batch_size"], lr=repro.base["lr"], steps=repro.steps)
    write(repro.run(rows, write if not args.report_only else lambda res: None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
