"""`dustdata inspect`: what a dataset holds, as tables (or one JSON object), and a PNG to look at.

The summary reads manifest.json, episodes.parquet and the statistics (stats.json where the
manifest records it, else computed from the `.npy` members). The PNG reads only the shards of
the few episodes it shows, and of those only the members it draws; so does the rerun recording
(`--rerun OUT.rrd`, dustdata.viz.rerun_log).
"""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from dustdata import stats
from dustdata.embodiment import Embodiment
from dustdata.samples import decode_jpeg, decode_npy, episode_of
from dustdata.shards.files import sha256_file
from dustdata.shards.manifest import DatasetError, load_manifest, read_episodes
from dustdata.shards.tarscan import scan

TOP_INSTRUCTIONS = 10
SHEET_EPISODES = 6
TABLE_FAILURES = 10
LEGEND_ROWS = 12  # more dims than this: legends get columns, so the panels stack to keep their width
RANGE_FIELDS = ("min", "q01", "mean", "q99", "max")
TABLE_RANGE_FIELDS = ("min", "q01", "q99", "max")  # mean and std are in --json; this keeps 80 columns


# -- the summary ----------------------------------------------------------------------

def _load_stats(root: Path, manifest: dict) -> tuple[dict, str]:
    """The dataset's statistics and where they came from."""
    recorded = manifest["stats"]
    if recorded:
        path = root / recorded["path"]
        if path.is_file() and sha256_file(path) == recorded["sha256"]:
            return json.loads(path.read_text()), recorded["path"]
        why = "missing" if not path.is_file() else "changed since recorded"
        source = f"computed ({recorded['path']} {why})"
    else:
        source = "computed (no stats.json recorded; run dustdata stats)"
    return stats.compute(root), source


def _ranges(stat_entry: dict) -> list[dict]:
    return [{"name": name, "norm": stat_entry["norm"][i], **{f: stat_entry[f][i] for f in RANGE_FIELDS}}
            for i, name in enumerate(stat_entry["names"])]


def summarize(root: str | Path) -> dict:
    """Everything `inspect` shows, as plain JSON values."""
    root = Path(root)
    manifest = load_manifest(root)
    rows = read_episodes(root)
    ok = [r for r in rows if r["status"] == "ok"]
    totals = manifest["totals"]
    frames = [r["frames"] for r in ok]
    by_emb = Counter(r["embodiment"] for r in ok)
    samples_by_emb = Counter()
    for r in ok:
        samples_by_emb[r["embodiment"]] += r["frames"]
    instructions = Counter(r["instruction"] for r in ok)
    stat, stats_source = _load_stats(root, manifest)

    embodiments, ranges = {}, {}
    for name, spec in manifest["embodiments"].items():
        emb = Embodiment(spec)
        embodiments[name] = {"id": emb.id, "state_dim": emb.state_dim,
                             "action_dim": emb.action_dim if emb.has_action else None,
                             "episodes": by_emb[name], "samples": samples_by_emb[name]}
        entry = stat["embodiments"].get(name, {})
        ranges[name] = {which: _ranges(entry[which]) for which in ("state", "action") if which in entry}

    return {
        "dataset": str(root),
        "episodes": totals["episodes"], "samples": totals["samples"], "shards": totals["shards"],
        "bytes": totals["bytes"],
        "duration_s": float(sum(r["duration_s"] for r in ok)),
        "episode_frames": {"min": min(frames), "mean": float(np.mean(frames)), "max": max(frames)} if frames else None,
        "fps": manifest["fps"], "k": manifest["k"],
        "cameras": {c: manifest["image_size"].get(c) for c in manifest["cameras"]},
        "embodiments": embodiments,
        "instructions": {"distinct": len(instructions),
                         "top": [{"instruction": text, "episodes": n}
                                 for text, n in instructions.most_common(TOP_INSTRUCTIONS)]},
        "ranges": ranges,
        "stats": {"recorded": manifest["stats"]["path"] if manifest["stats"] else None, "ranges_from": stats_source},
        "embedder": manifest["embedder"],
        "parts": manifest.get("parts"),
        "failures": manifest["failures"],
    }


# -- tables ---------------------------------------------------------------------------

def _embedder_text(embedder: dict | None) -> str:
    from rich.markup import escape

    if embedder is None:
        return "none (run dustdata embed)"
    # The headline fields; the full provenance is in manifest.json and in --json.
    parts = [f"model {embedder['model']}" if "model" in embedder else None,
             f"{embedder['tokens']} tokens x {embedder['dim']} {embedder.get('dtype', '')}".strip()
             if "tokens" in embedder and "dim" in embedder else None,
             f"cameras {','.join(embedder['cameras'])}" if embedder.get("cameras") else None,
             f"target {embedder['target_camera']}" if embedder.get("target_camera") else None,
             f"weights sha256 {embedder['weights_sha256'][:12]}" if embedder.get("weights_sha256") else None,
             f"{embedder['instructions']['count']} instructions" if isinstance(embedder.get("instructions"), dict)
             and "count" in embedder["instructions"] else None]
    rest = ", ".join(p for p in parts if p)
    text = escape(embedder["name"] + (f" ({rest})" if rest else ""))
    if embedder.get("semantic") is False:
        text += "\n[bold red]random-feature embeddings, NOT semantic[/]"
    elif embedder.get("semantic") is True:
        text += "  semantic"
    return text


def _num(x: float) -> str:
    return f"{x:.4g}"


def _duration(seconds: float) -> str:
    return f"{seconds / 3600:.2f} h ({seconds:,.0f} s)" if seconds >= 3600 else f"{seconds:.1f} s"


def _table(title: str, caption: str | None = None, **kw):
    from rich import box
    from rich.table import Table

    return Table(title=title, caption=caption, title_justify="left", caption_justify="left",
                 box=box.SIMPLE_HEAD, show_edge=False, **kw)


def tables(s: dict) -> list:
    """The summary as rich renderables: overview, embodiments, instructions, ranges, failures."""
    from rich.markup import escape

    overview = _table(f"dataset {escape(s['dataset'])}", show_header=False)
    overview.add_column(style="bold")
    overview.add_column()
    ef = s["episode_frames"]
    cameras = ", ".join(escape(c) + (f" {hw[0]}x{hw[1]}" if hw else "") for c, hw in s["cameras"].items())
    for field, value in [
        ("episodes", f"{s['episodes']:,}"), ("samples", f"{s['samples']:,}"), ("shards", f"{s['shards']:,}"),
        ("bytes", f"{s['bytes']:,} ({s['bytes'] / 1e6:.1f} MB)"),
        ("duration", _duration(s["duration_s"])),
        ("episode length", f"{ef['min']} / {ef['mean']:.1f} / {ef['max']} frames (min / mean / max)" if ef else "-"),
        ("fps", f"{s['fps']:g}"), ("k", str(s["k"])), ("cameras", cameras),
        ("stats", escape(s["stats"]["ranges_from"])),
        ("embedder", _embedder_text(s["embedder"])),
        *([("parts", escape(", ".join(s["parts"])))] if s["parts"] else []),
        ("failures", str(len(s["failures"]))),
    ]:
        overview.add_row(field, value)
    out = [overview]

    embs = _table("embodiments")
    for col in ("name", "id", "state dims", "action dims", "episodes", "samples"):
        embs.add_column(col, justify="left" if col == "name" else "right")
    for name, e in s["embodiments"].items():
        action = "none" if e["action_dim"] is None else str(e["action_dim"])
        embs.add_row(escape(name), str(e["id"]), str(e["state_dim"]), action, f"{e['episodes']:,}", f"{e['samples']:,}")
    out.append(embs)

    ins = s["instructions"]
    more = ins["distinct"] - len(ins["top"])
    instr = _table(f"instructions ({ins['distinct']} distinct)", f"and {more} more" if more > 0 else None)
    instr.add_column("episodes", justify="right")
    instr.add_column("instruction")
    for item in ins["top"]:
        instr.add_row(f"{item['episodes']:,}", escape(item["instruction"]) or "[dim](empty)[/]")
    out.append(instr)

    for name, per in s["ranges"].items():
        if not per:
            out.append(f"[bold]{escape(name)}[/]: no state/action dimensions")
        for which, dims in per.items():
            t = _table(f"{escape(name)} {which}" + (" (a_t, first row of each chunk)" if which == "action" else ""))
            t.add_column("#", justify="right")
            t.add_column("name", min_width=min(24, max(len(d["name"]) for d in dims)))
            t.add_column("norm")
            for col in TABLE_RANGE_FIELDS:
                t.add_column(col, justify="right")
            for i, d in enumerate(dims):
                t.add_row(str(i), escape(d["name"]), d["norm"], *(_num(d[f]) for f in TABLE_RANGE_FIELDS))
            out.append(t)

    if s["failures"]:
        extra = len(s["failures"]) - TABLE_FAILURES
        fails = _table(f"failures ({len(s['failures'])})", f"and {extra} more in manifest.json" if extra > 0 else None)
        fails.add_column("source")
        fails.add_column("reason")
        for f in s["failures"][:TABLE_FAILURES]:
            fails.add_row(escape(f["source"]), escape(f["reason"]))
        out.append(fails)
    return out


# -- the PNG --------------------------------------------------------------------------

def _read_members(shard: Path, want) -> dict[str, dict[str, bytes]]:
    """{key: {suffix: bytes}} for the members of one shard that `want(key, suffix)` accepts."""
    out: dict[str, dict[str, bytes]] = {}
    for key, suffix, data in scan(shard, want):
        out.setdefault(key, {})[suffix] = data
    return out


def _pick(ok: list[dict], n: int) -> list[dict]:
    """Up to n episodes spread evenly over the dataset, first and last included."""
    idx = np.unique(np.linspace(0, len(ok) - 1, min(n, len(ok))).round().astype(int))
    return [ok[i] for i in idx]


def _frame_ts(frames: int) -> list[int]:
    return [0, frames // 2, frames - 1]


def _load_png_data(root: Path, manifest: dict, episodes: list[dict], traj_uid: str | None):
    """Frames {uid: {t: {cam: rgb}}} of the picked episodes, and the rows of the plotted episode."""
    cameras = manifest["cameras"]
    frame_keys = {f"{r['uid']}_{t:06d}": (r["uid"], t) for r in episodes for t in _frame_ts(r["frames"])}
    frames: dict[str, dict[int, dict]] = {r["uid"]: {} for r in episodes}
    traj: dict[str, dict[str, bytes]] = {}

    def want(key: str, suffix: str) -> bool:
        if key in frame_keys and suffix.endswith(".jpg"):
            return True
        return suffix in ("state.npy", "action.npy", "meta.json") and episode_of(key) == traj_uid

    for shard in dict.fromkeys(r["shard"] for r in episodes):
        for key, members in _read_members(root / shard, want).items():
            if key in frame_keys:
                uid, t = frame_keys[key]
                frames[uid][t] = {c: decode_jpeg(members[f"{c}.jpg"]) for c in cameras if f"{c}.jpg" in members}
            if "meta.json" in members:
                traj[key] = members
    return frames, list(traj.values())


def _plot_sheet(fig, manifest: dict, episodes: list[dict], frames: dict) -> None:
    cameras = manifest["cameras"]
    rows = fig.subfigures(len(episodes), 1, squeeze=False)[:, 0]
    for sub, r in zip(rows, episodes):
        instruction = r["instruction"] if len(r["instruction"]) <= 90 else r["instruction"][:89] + "…"
        sub.suptitle(f"{r['uid']}  ({r['embodiment']}, {r['frames']} frames): {instruction}",
                     fontsize=9, x=0.01, ha="left")
        axes = sub.subplots(1, 3 * len(cameras), squeeze=False)[0]
        for ci, cam in enumerate(cameras):
            for j, t in enumerate(_frame_ts(r["frames"])):
                ax = axes[3 * ci + j]
                ax.set_xticks([])
                ax.set_yticks([])
                img = frames[r["uid"]].get(t, {}).get(cam)
                if img is None:
                    ax.text(0.5, 0.5, "missing", ha="center", va="center", transform=ax.transAxes, color="red")
                else:
                    ax.imshow(img)
                ax.set_title(f"{cam}  t={t}", fontsize=8)


def _trajectory_grid(emb: Embodiment) -> tuple[int, int]:
    panels = 2 if emb.has_action else 1
    return (panels, 1) if max(emb.state_dim, emb.action_dim) > LEGEND_ROWS else (1, panels)


def _plot_trajectory(fig, manifest: dict, row: dict | None, traj: list[dict]) -> None:
    if row is None:
        ax = fig.subplots()
        ax.axis("off")
        ax.text(0.5, 0.5, "no state/action in this dataset (video only)", ha="center", va="center", fontsize=11)
        return
    emb = Embodiment(manifest["embodiments"][row["embodiment"]])
    metas = sorted(((json.loads(m["meta.json"]), m) for m in traj), key=lambda p: p[0]["t"])
    ts = np.array([meta["timestamp_ns"] for meta, _ in metas], np.int64)
    seconds = (ts - ts[0]) / 1e9
    series = [("state", np.stack([decode_npy(m["state.npy"]) for _, m in metas]))]
    if emb.has_action:
        series.append(("action", np.stack([decode_npy(m["action.npy"])[0] for _, m in metas])))
    fig.suptitle(f"episode {row['uid']} ({emb.name}): state and action over time", fontsize=10)
    axes = fig.subplots(*_trajectory_grid(emb), squeeze=False).ravel()
    for ax, (which, values) in zip(axes, series):
        for i, (name, v) in enumerate(zip(emb.dim_names(which), values.T)):
            # 10 colours, then the same colours dashed and dotted: every dim stays tellable in the legend.
            ax.plot(seconds, v, label=name, lw=1.2, color=f"C{i % 10}", ls=("-", "--", ":")[i // 10 % 3])
        ax.set_title("state" if which == "state" else "action a_t (first row of each chunk)", fontsize=9)
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), ncol=-(-values.shape[1] // LEGEND_ROWS))


def write_png(root: str | Path, path: str | Path) -> Path:
    """Contact sheet (first/middle/last frame per camera of a few episodes) above one episode's plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root = Path(root)
    manifest = load_manifest(root)
    ok = [r for r in read_episodes(root) if r["status"] == "ok"]
    if not ok:
        raise DatasetError(f"{root}: no episodes to show")
    episodes = _pick(ok, SHEET_EPISODES)
    embodiment_of = {r["uid"]: Embodiment(manifest["embodiments"][r["embodiment"]]) for r in episodes}
    plotted = next((r for r in episodes if embodiment_of[r["uid"]].state_dim), None)
    frames, traj = _load_png_data(root, manifest, episodes, plotted["uid"] if plotted else None)
    if plotted and not traj:
        raise DatasetError(f"{root / plotted['shard']}: holds no samples of episode {plotted['uid']} "
                           f"(episodes.parquet says it does; run dustdata validate)")

    n_cols = 3 * len(manifest["cameras"])
    h, w = np.median([hw for hw in manifest["image_size"].values()], axis=0)
    # Wide enough for the titles and the plot's legends; cells grow to fill it, up to a limit.
    width = max(n_cols * 1.7, 10.0 if plotted else 7.0)
    cell = min(width / n_cols, 2.5)
    sheet_h = len(episodes) * (cell * h / w + 0.5)
    traj_h = 3.4 * _trajectory_grid(embodiment_of[plotted["uid"]])[0] + 0.2 if plotted else 0.6
    fig = plt.figure(figsize=(width, sheet_h + traj_h + 0.4), layout="constrained")
    t = manifest["totals"]
    fig.suptitle(f"{root.resolve().name}: {t['episodes']} episodes, {t['samples']} samples, {t['shards']} shard(s) "
                 f"(first / middle / last frame per camera)", fontsize=11)
    top, bottom = fig.subfigures(2, 1, height_ratios=[sheet_h, traj_h])
    _plot_sheet(top, manifest, episodes, frames)
    _plot_trajectory(bottom, manifest, plotted, traj)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


# -- the verb -------------------------------------------------------------------------

def inspect(root: str | Path, png: str | Path | None = None, as_json: bool = False, rerun: str | Path | None = None,
            episodes: str | None = None) -> int:
    """Print the summary (rich tables, or one JSON object with as_json); write the PNG and the rerun
    recording of the `episodes` (see dustdata.viz.rerun_log.select_episodes) if asked."""
    if episodes is not None and rerun is None:
        raise DatasetError("--episodes picks the episodes of the rerun recording: pass --rerun OUT.rrd too")
    if rerun is not None:
        from dustdata.viz.rerun_log import check_target

        check_target(rerun)   # before the work: a folder it cannot write is one line, at once
    summary = summarize(root)
    if png is not None:
        summary["png"] = str(write_png(root, png))
    if rerun is not None:
        from dustdata.viz.rerun_log import write_dataset

        summary["rerun"] = write_dataset(root, rerun, episodes)
    if as_json:
        print(json.dumps(summary, indent=2))
        return 0
    from rich.console import Console

    console = Console()
    for i, renderable in enumerate(tables(summary)):
        if i:
            console.print()
        console.print(renderable)
    if png is not None:
        console.print(f"wrote {summary['png']}", markup=False)
    if rerun is not None:
        shown = summary["rerun"]["episodes"]
        console.print(f"wrote {summary['rerun']['path']} ({len(shown)} episode{'s' if len(shown) != 1 else ''}: "
                      f"{', '.join(e['uid'] for e in shown[:5])}{', ...' if len(shown) > 5 else ''}); "
                      f"open it with: rerun {summary['rerun']['path']}", markup=False, soft_wrap=True)
    return 0
