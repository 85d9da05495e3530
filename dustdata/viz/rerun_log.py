"""Rerun recordings (.rrd) of dataset episodes and of evaluation rollouts; open one with `rerun OUT.rrd`.

    dustdata inspect data/robot --rerun robot.rrd --episodes 0-2,7
    dustdata eval runs/finetune --rerun rollouts.rrd --rerun-episodes 4

A file holds one recording. Each episode is an entity subtree, and a tab of the viewer's layout:

    /episode/<id>/camera/<cam>          EncodedImage: the frames (a dataset's JPEG members as they are)
    /episode/<id>/state/<name>          Scalars, one entity per named dimension of the embodiment
    /episode/<id>/action/<name>         Scalars: a dataset's a_t (first row of each chunk); a rollout's
                                        executed action
    /episode/<id>/plan/<name>/<call>    a rollout's chunk as predicted at each re-plan, on the steps it covers
    /episode/<id>/sync/<stream>         a converted log's skew per stream (ms): p50, p95 and max over the
                                        episode from the manifest's sync report (a summary: drawn flat from
                                        the first to the last frame)
    /episode/<id>/instruction           TextLog
    /episode/<id>/outcome, success      a rollout's end: TextLog, and Scalars 1 / 0 at its last step
    /episode/<id>/info                  TextDocument (static): what the episode is; its sync report as a table

Timelines: `time`, a duration: seconds since the episode's first timestamp (meta.json's timestamp_ns;
a rollout's step / control rate), and `frame`, the sample index t (a rollout's control step). Every
episode starts at 0: a tab scrubs its episode from the start.

`rerun` is imported by the functions that write, never at import: `RolloutTrace` (what an evaluation
worker gathers) needs only numpy and OpenCV.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from dustdata.viz import RecordingError

ROOT = "episode"
JPEG_QUALITY = 90
APPLICATION = "dustdata"
TIMELINE = "time"
EXECUTED, PLANNED = [31, 119, 180], [255, 127, 14, 150]   # a rollout's actions: executed, and the chunks planned


# -- shared ---------------------------------------------------------------------------

def _rerun():
    try:
        import rerun
    except ImportError:
        raise RecordingError("rerun-sdk is not installed (pip install 'rerun-sdk>=0.46,<0.47')") from None
    return rerun


def entity(*parts) -> str:
    """An entity path from raw parts (a stream `camera:side`, a dim `joint 1`, a uid with `/`), escaped."""
    from rerun import escape_entity_path_part

    return "/" + "/".join(escape_entity_path_part(str(p)) for p in parts)


def check_target(path) -> Path:
    """The .rrd to write, refused in one line if its folder cannot take it (checked by writing there)."""
    _rerun()
    path = Path(path)
    if path.suffix != ".rrd":
        raise RecordingError(f"{path}: a rerun recording is named *.rrd")
    if path.is_dir():
        raise RecordingError(f"{path}: is a folder")
    folder = path.parent
    if not folder.is_dir():
        why = "is not a folder" if folder.exists() else "no such folder"
        raise RecordingError(f"{path}: cannot write the recording: {folder}: {why}")
    probe = folder / f".{path.name}.probe"
    try:
        with open(probe, "xb"):
            pass
        probe.unlink()
    except OSError as exc:
        raise RecordingError(f"{path}: cannot write the recording in {folder}: {exc.strerror or exc}") from None
    return path


class _Recording:
    """One recording stream saved to `path` through a temporary file, renamed there once complete."""

    def __init__(self, path: Path, name: str, blueprint):
        rr = _rerun()
        self.rr, self.path = rr, check_target(path)
        self.tmp = self.path.with_name(f".{self.path.name}.tmp")
        self.rec = rr.RecordingStream(APPLICATION)
        self.rec.set_log_time_enabled(False)    # the episode's own timelines only
        self.rec.set_log_tick_enabled(False)
        self.rec.save(str(self.tmp), default_blueprint=blueprint)
        self.rec.send_recording_name(name)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.rec.flush()
        self.rec.disconnect()
        if exc_type is None:
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)
        return False

    def indexes(self, frames, time_ns) -> list:
        rr = self.rr
        return [rr.TimeColumn("frame", sequence=np.asarray(frames, np.int64)),
                rr.TimeColumn(TIMELINE, duration=np.asarray(time_ns, np.int64).astype("timedelta64[ns]"))]

    def images(self, path: str, idx: list, jpegs: list[bytes]) -> None:
        self.rec.send_columns(path, indexes=idx, columns=self.rr.EncodedImage.columns(
            blob=jpegs, media_type=["image/jpeg"] * len(jpegs)))

    def series(self, parts: tuple, names: list[str], idx: list, values: np.ndarray, **style) -> None:
        """One Scalars entity per named column of values [T, d] (style: SeriesLines' colors, widths)."""
        rr = self.rr
        for name, column in zip(names, np.asarray(values, np.float64).T):
            path = entity(*parts, name)
            self.rec.log(path, rr.SeriesLines(names=name, **style), static=True)
            self.rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=column))

    def text(self, path: str, idx: list, texts: list[str], levels: list[str] | None = None) -> None:
        self.rec.send_columns(path, indexes=idx, columns=self.rr.TextLog.columns(
            text=texts, level=levels or ["INFO"] * len(texts)))

    def document(self, path: str, markdown: str) -> None:
        self.rec.log(path, self.rr.TextDocument(markdown, media_type="text/markdown"), static=True)


def _md(value) -> str:
    return str(value).replace("|", "\\|").replace("\n", " ")


def _table(rows: list[tuple]) -> list[str]:
    return ["| | |", "|---|---|", *(f"| {_md(k)} | {_md(v)} |" for k, v in rows)]


def _tab(name: str, base: tuple, cameras: list[str], plots: list, docs: bool = True):
    """A viewer tab for one episode: its cameras, its plots, its info document and text log."""
    import rerun.blueprint as rrb

    columns, shares = [], []
    if cameras:
        columns.append(rrb.Vertical(*[rrb.Spatial2DView(origin=entity(*base, "camera", c), name=c) for c in cameras]))
        shares.append(1.0)
    if plots:
        columns.append(rrb.Grid(*plots) if len(plots) > 3 else rrb.Vertical(*plots))
        shares.append(2.0)
    if docs:
        columns.append(rrb.Vertical(rrb.TextDocumentView(origin=entity(*base, "info"), name="info"),
                                    rrb.TextLogView(origin=entity(*base), name="log")))
        shares.append(1.0)
    return rrb.Horizontal(*columns, column_shares=shares, name=name)


def _blueprint(tabs: list):
    import rerun.blueprint as rrb

    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(timeline=TIMELINE), collapse_panels=False)


# -- dataset episodes (`dustdata inspect --rerun`) ------------------------------------

def select_episodes(rows: list[dict], spec: str | None) -> list[dict]:
    """Episodes of a dataset (its ok rows of episodes.parquet, in order) by `spec`: None for the first;
    `all`; or a comma list of indices `3`, inclusive ranges `0-4` and uids (a uid is matched first)."""
    from dustdata.shards.manifest import DatasetError

    if not rows:
        raise DatasetError("the dataset has no episodes to record")
    if spec is None:
        return rows[:1]
    by_uid = {r["uid"]: i for i, r in enumerate(rows)}
    span = f"the dataset has {len(rows)} episode{'s' if len(rows) != 1 else ''} (0-{len(rows) - 1})"
    picked: list[int] = []
    for item in (s.strip() for s in spec.split(",")):
        if not item:
            continue
        if item == "all":
            picked += range(len(rows))
        elif item in by_uid:
            picked.append(by_uid[item])
        elif item.isdigit() or (item.count("-") == 1 and all(p.strip().isdigit() for p in item.split("-"))):
            a, _, b = item.partition("-")
            lo, hi = int(a), int(b or a)
            if hi < lo:
                raise DatasetError(f"--episodes {item}: an empty range (write {hi}-{lo})")
            if hi >= len(rows):
                raise DatasetError(f"--episodes {item}: out of range: {span}")
            picked += range(lo, hi + 1)
        else:
            raise DatasetError(f"--episodes {item}: no episode with this uid, and not an index or range A-B; {span}")
    if not picked:
        raise DatasetError(f"--episodes {spec!r}: selects no episode")
    return [rows[i] for i in dict.fromkeys(picked)]


def _episode_samples(root: Path, row: dict, cameras: list[str]) -> list[tuple[dict, dict]]:
    """(meta, members) of one episode's samples, in t order; only the members drawn."""
    from dustdata.samples import episode_of
    from dustdata.shards.manifest import DatasetError
    from dustdata.shards.rewrite import read_samples

    uid = row["uid"]
    wanted = {"meta.json", "state.npy", "action.npy", "instruction.txt", *(f"{c}.jpg" for c in cameras)}
    shard = root / row["shard"]
    samples = read_samples(shard, lambda key, suffix: suffix in wanted and episode_of(key) == uid)
    if not samples:
        raise DatasetError(f"{shard}: holds no samples of episode {uid} (episodes.parquet says it does; "
                           f"run dustdata validate)")
    out = []
    for key, members in samples:
        if "meta.json" not in members:
            raise DatasetError(f"{shard}: {key}: member meta.json missing")
        out.append((json.loads(members["meta.json"]), members))
    return sorted(out, key=lambda p: p[0]["t"])


def _stacked(shard: str, samples: list[tuple[dict, dict]], member: str, first_row: bool = False) -> np.ndarray:
    from dustdata.samples import decode_npy
    from dustdata.shards.manifest import DatasetError

    values = []
    for meta, m in samples:
        if member not in m:
            raise DatasetError(f"{shard}: {meta['episode']}_{meta['t']:06d}: member {member} missing")
        v = decode_npy(m[member])
        values.append(v[0] if first_row else v)
    return np.stack(values)


def _sync_rows(report: dict) -> list[str]:
    lines = ["", "## sync report", "", f"{report.get('ticks', '?')} ticks of the clock, "
             f"{report.get('dropped_ticks', 0)} dropped (a stream could not serve them); skew in ms at the kept ticks",
             "", "| stream | mode | messages | rate Hz | skew p50 | p95 | max | unserved ticks |",
             "|---|---|---|---|---|---|---|---|"]
    for name, s in report.get("streams", {}).items():
        sk = s.get("skew_ms", {})
        lines.append("| " + " | ".join(_md(v) for v in (name, s.get("mode"), s.get("messages"), s.get("rate_hz"),
                                                         sk.get("p50"), sk.get("p95"), sk.get("max"),
                                                         s.get("unserved_ticks"))) + " |")
    if report.get("notes"):
        lines += ["", "notes: " + _md("; ".join(map(str, report["notes"])))]
    return lines


def _dataset_tab(manifest: dict, row: dict):
    import rerun.blueprint as rrb

    from dustdata.embodiment import Embodiment

    base = (ROOT, row["uid"])
    emb = Embodiment(manifest["embodiments"][row["embodiment"]])
    plots = []
    if emb.state_dim:
        plots.append(rrb.TimeSeriesView(origin=entity(*base, "state"), name="state"))
    if emb.has_action and emb.action_dim:
        plots.append(rrb.TimeSeriesView(origin=entity(*base, "action"), name="action a_t (first row of each chunk)"))
    if (manifest.get("sync") or {}).get(row["uid"]):
        plots.append(rrb.TimeSeriesView(origin=entity(*base, "sync"), name="sync skew ms (p50, p95, max)"))
    return _tab(row["uid"], base, list(manifest["cameras"]), plots)


def _log_dataset_episode(out: _Recording, manifest: dict, row: dict, samples: list[tuple[dict, dict]]) -> dict:
    from dustdata.embodiment import Embodiment

    uid, shard = row["uid"], row["shard"]
    base = (ROOT, uid)
    frames = np.array([meta["t"] for meta, _ in samples], np.int64)
    ts = np.array([meta["timestamp_ns"] for meta, _ in samples], np.int64)
    rel = ts - ts[0]
    idx = out.indexes(frames, rel)
    shown = {}
    for cam in manifest["cameras"]:
        have = [i for i, (_, m) in enumerate(samples) if f"{cam}.jpg" in m]
        if have:
            out.images(entity(*base, "camera", cam), out.indexes(frames[have], rel[have]),
                       [samples[i][1][f"{cam}.jpg"] for i in have])
        shown[cam] = len(have)
    emb = Embodiment(manifest["embodiments"][row["embodiment"]])
    if emb.state_dim:
        out.series((*base, "state"), emb.dim_names("state"), idx, _stacked(shard, samples, "state.npy"))
    if emb.has_action and emb.action_dim:
        out.series((*base, "action"), emb.dim_names("action"), idx,
                   _stacked(shard, samples, "action.npy", first_row=True))
    # the instruction where it is given and where it changes
    texts = [m["instruction.txt"].decode() if "instruction.txt" in m else row["instruction"] for _, m in samples]
    changes = [i for i, text in enumerate(texts) if i == 0 or text != texts[i - 1]]
    out.text(entity(*base, "instruction"), out.indexes(frames[changes], rel[changes]), [texts[i] for i in changes])
    sync = (manifest.get("sync") or {}).get(uid)
    ends = [0, len(frames) - 1]
    for stream, s in (sync or {}).get("streams", {}).items():
        sk = s.get("skew_ms") or {}
        if sk.get("p50") is None:
            continue
        path = entity(*base, "sync", stream)
        out.rec.log(path, out.rr.SeriesLines(names=[f"{stream} p50", f"{stream} p95", f"{stream} max"]), static=True)
        out.rec.send_columns(path, indexes=out.indexes(frames[ends], rel[ends]), columns=out.rr.Scalars.columns(
            scalars=np.array([[sk["p50"], sk["p95"], sk["max"]]] * 2, np.float64)))
    info = [f"# episode {_md(uid)}", "", *_table([
        ("source", row.get("source")), ("embodiment", row["embodiment"]), ("shard", shard),
        ("frames", f"{len(frames)} ({rel[-1] / 1e9:.3f} s from the first to the last timestamp)"),
        ("instruction", texts[0] or "(empty)")])]
    if sync:
        info += _sync_rows(sync)
    out.document(entity(*base, "info"), "\n".join(info))
    return {"uid": uid, "frames": int(len(frames)), "cameras": shown,
            "sync_streams": len((sync or {}).get("streams", {}))}


def write_dataset(root, path, episodes: str | None = None) -> dict:
    """Record the selected episodes of a dataset (see select_episodes) to `path` (.rrd)."""
    from dustdata.shards.manifest import load_manifest, read_episodes

    root = Path(root)
    check_target(path)
    manifest = load_manifest(root)
    rows = select_episodes([r for r in read_episodes(root) if r["status"] == "ok"], episodes)
    blueprint = _blueprint([_dataset_tab(manifest, r) for r in rows])
    name = f"{root.resolve().name}: {len(rows)} episode{'s' if len(rows) != 1 else ''}"
    logged = []
    with _Recording(Path(path), name, blueprint) as out:
        for row in rows:
            logged.append(_log_dataset_episode(out, manifest, row, _episode_samples(root, row, manifest["cameras"])))
    return {"path": str(path), "episodes": logged}


# -- evaluation rollouts (`dustdata eval --rerun`) ------------------------------------

class RolloutTrace:
    """What one rollout showed and did, gathered where it runs (an evaluation worker: no rerun needed
    there): every camera's frames as JPEG, the states, the executed actions and each re-plan's chunk.
    Frame i is the observation after i steps; the action of frame i is the one executed from it."""

    def __init__(self, name: str, task: str, seed: int, setting: str):
        self.name, self.task, self.seed, self.setting = name, task, seed, setting
        self.frames: dict[str, list[bytes]] = {}
        self.states: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.plans: list[tuple[int, np.ndarray]] = []
        self.instruction = ""

    def observe(self, obs: dict) -> None:
        from dustdata.samples import encode_jpeg

        for cam, rgb in obs.get("images", {}).items():
            self.frames.setdefault(cam, []).append(encode_jpeg(np.asarray(rgb), JPEG_QUALITY))
        self.states.append(np.asarray(obs["state"], np.float32))
        self.instruction = self.instruction or obs.get("instruction", "")

    def plan(self, chunk: np.ndarray) -> None:
        self.plans.append((len(self.states) - 1, np.asarray(chunk, np.float32)))

    def act(self, action: np.ndarray) -> None:
        self.actions.append(np.asarray(action, np.float32))

    def result(self, success: bool) -> dict:
        """Plain values, picklable from a worker process."""
        return {"name": self.name, "task": self.task, "seed": self.seed, "setting": self.setting,
                "instruction": self.instruction, "success": bool(success), "frames": self.frames,
                "states": np.stack(self.states), "actions": np.stack(self.actions) if self.actions else None,
                "plans": self.plans}


def _rollout_tab(trace: dict, state_names: list[str], action_names: list[str]):
    import rerun.blueprint as rrb

    base = (ROOT, trace["name"])
    chunked = any(len(chunk) > 1 for _, chunk in trace["plans"])
    plots = []
    for name in action_names:
        contents = [entity(*base, "action", name)] + ([entity(*base, "plan", name) + "/**"] if chunked else [])
        plots.append(rrb.TimeSeriesView(origin=entity(*base), contents=contents, name=f"action {name}"))
    plots.append(rrb.TimeSeriesView(origin=entity(*base, "state"), name="state"))
    outcome = "success" if trace["success"] else "failure"
    return _tab(f"{trace['task']} {trace['seed']} ({trace['setting']}): {outcome}", base,
                sorted(trace["frames"]), plots)


def _log_rollout(out: _Recording, trace: dict, state_names: list[str], action_names: list[str],
                 rate_hz: float, policy: str) -> dict:
    base = (ROOT, trace["name"])
    step_ns = 1e9 / rate_hz

    def at(frames):
        frames = np.asarray(frames, np.int64)
        return out.indexes(frames, np.round(frames * step_ns))

    n = len(trace["states"])
    for cam, jpegs in sorted(trace["frames"].items()):
        out.images(entity(*base, "camera", cam), at(range(len(jpegs))), jpegs)
    out.series((*base, "state"), state_names, at(range(n)), trace["states"])
    steps = 0 if trace["actions"] is None else len(trace["actions"])
    if steps:
        out.series((*base, "action"), action_names, at(range(steps)), trace["actions"], colors=EXECUTED, widths=2.0)
    chunked = any(len(chunk) > 1 for _, chunk in trace["plans"])
    if chunked:   # a chunk of one action is the executed action (the expert's): nothing to show beside it
        width = len(str(max(1, len(trace["plans"]) - 1)))
        for call, (frame, chunk) in enumerate(trace["plans"]):
            for name, column in zip(action_names, np.asarray(chunk, np.float64).T):
                path = entity(*base, "plan", name, f"{call:0{width}d}")
                out.rec.log(path, out.rr.SeriesLines(names=f"plan @{frame}", colors=PLANNED, widths=1.0), static=True)
                out.rec.send_columns(path, indexes=at(frame + np.arange(len(chunk))),
                                     columns=out.rr.Scalars.columns(scalars=column))
    out.text(entity(*base, "instruction"), at([0]), [trace["instruction"]])
    last = [n - 1]
    outcome = (f"success after {steps} steps" if trace["success"]
               else f"failure: not done after {steps} steps (the task's horizon)")
    out.text(entity(*base, "outcome"), at(last), [outcome], ["INFO" if trace["success"] else "WARN"])
    out.rec.log(entity(*base, "success"), out.rr.SeriesLines(names="success"), static=True)
    out.rec.send_columns(entity(*base, "success"), indexes=at(last),
                         columns=out.rr.Scalars.columns(scalars=[1.0 if trace["success"] else 0.0]))
    out.document(entity(*base, "info"), "\n".join([f"# rollout {_md(trace['name'])}", "", *_table([
        ("policy", policy), ("task", trace["task"]), ("seed", trace["seed"]), ("setting", trace["setting"]),
        ("instruction", trace["instruction"]), ("outcome", outcome), ("re-plans", len(trace["plans"])),
        ("control rate", f"{rate_hz:g} Hz")])]))
    return {"name": trace["name"], "frames": n, "steps": steps, "plans": len(trace["plans"]),
            "cameras": {cam: len(j) for cam, j in trace["frames"].items()}, "success": trace["success"]}


def write_rollouts(path, traces: list[dict], *, embodiment: str, rate_hz: float, policy: str = "") -> dict:
    """Record rollouts (RolloutTrace.result() of each, in episode order) to `path` (.rrd)."""
    from dustdata.embodiment import Embodiment

    emb = Embodiment.resolve(embodiment)
    state_names, action_names = emb.dim_names("state"), emb.dim_names("action")
    blueprint = _blueprint([_rollout_tab(t, state_names, action_names) for t in traces])
    logged = []
    with _Recording(Path(path), f"eval {policy} on {embodiment}: {len(traces)} rollouts", blueprint) as out:
        for trace in traces:
            logged.append(_log_rollout(out, trace, state_names, action_names, rate_hz, policy))
    return {"path": str(path), "episodes": logged}
