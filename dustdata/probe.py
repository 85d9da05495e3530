"""`dustdata probe`: what is in a log, and a topic-map config to start converting it.

Like `mcap info` / `ros2 bag info`: per topic the message type, encoding, count, rate, time
span, and for images the size and encoding. Then a suggested config that `dustdata convert`
accepts as it is (cameras, the joint-state topic and joint names, a gripper), printed as YAML.
"""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np
import yaml
from rich.console import Console
from rich.table import Table

import schemas
from dustdata.convert import ConvertError, TopicError, ros_msgs
from dustdata.convert.logs import find_sources, open_log
from dustdata.sync import observed_rate


def _kind(path: Path) -> str:
    return "mcap" if path.is_file() and path.suffix == ".mcap" else "rosbag"


def _sources(srcs) -> list[tuple[Path, str]]:
    out = []
    for src in map(Path, srcs):
        if src.is_file():
            out.append((src, _kind(src)))
        else:
            bags = find_sources([src], "rosbag")
            inside = [b for b in bags if b.is_dir()]
            out += [(b, "rosbag") for b in bags]
            out += [(m, "mcap") for m in find_sources([src], "mcap") if not any(b in m.parents for b in inside)]
    return sorted(set(out))


def probe_one(path: Path, kind: str, typestore: str = "ROS2_HUMBLE") -> dict:
    """Everything probe reports of one log, as plain JSON values."""
    options = {"default_typestore": typestore} if kind == "rosbag" else {}
    with open_log(path, kind, **options) as reader:
        topics = reader.topics()
        errors = {t: ti.error for t, ti in topics.items() if ti.error}
        while True:  # a topic whose messages do not decode is reported, and the pass starts over without it
            info = {t: {"msgtype": ti.msgtype, "encoding": ti.encoding, "count": ti.count if t in errors else 0,
                        "log_ns": [], "stamp_ns": []} for t, ti in topics.items()}
            first: dict[str, object] = {}
            try:
                for m in reader.messages([t for t in topics if t not in errors]):
                    entry = info[m.topic]
                    entry["count"] += 1
                    entry["log_ns"].append(m.log_time_ns)
                    stamp = ros_msgs.stamp_ns(m.msg)
                    if stamp is not None:
                        entry["stamp_ns"].append(stamp)
                    first.setdefault(m.topic, m.msg)
                break
            except TopicError as exc:
                errors[exc.topic] = str(exc).split(": ", 1)[-1]
        out = {"path": str(path), "kind": kind, "notes": list(reader.notes), "metadata": reader.metadata(),
               "topics": {}}
        for topic, e in sorted(info.items()):
            log_ns = np.asarray(e["log_ns"], np.int64)
            row = {"msgtype": e["msgtype"], "encoding": e["encoding"], "count": e["count"],
                   "rate_hz": round(observed_rate(log_ns), 3) if len(log_ns) > 1 else None,
                   "start_s": float(log_ns.min()) / 1e9 if len(log_ns) else None,
                   "end_s": float(log_ns.max()) / 1e9 if len(log_ns) else None,
                   "header_stamps": bool(e["stamp_ns"])}
            if topic in errors:
                row["error"] = errors[topic]
            if e["msgtype"] in ros_msgs.IMAGE_TYPES and topic in first:
                try:
                    h, w, enc = ros_msgs.image_size(first[topic], e["msgtype"])
                    row["image"] = {"height": h, "width": w, "encoding": enc}
                except ConvertError as exc:
                    row["image"] = {"error": str(exc)}
            if e["msgtype"] == "sensor_msgs/JointState" and topic in first:
                row["joints"] = [str(n) for n in ros_msgs.field(first[topic], "name")]
            out["topics"][topic] = row
        out["suggested_config"] = suggest_config(out)
        return out


def _camera_name(topic: str, taken: set) -> str:
    parts = [p for p in topic.strip("/").split("/") if p not in ("image_raw", "compressed", "image", "color")]
    name = re.sub(r"[^A-Za-z0-9_]", "_", parts[0] if parts else "camera")
    name = re.sub(r"^(cam_|camera_)", "", name) or "camera"
    if not name[0].isalpha():
        name = "cam_" + name
    while name in taken:
        name += "_2"
    taken.add(name)
    return name


def _instruction(found: dict):
    if "instruction" in found["metadata"]:
        return {"metadata": "instruction"}
    strings = [t for t, r in found["topics"].items() if r["msgtype"] == "std_msgs/String" and r["count"]
               and "instruction" in t.lower()]
    return {"topic": strings[0]} if strings else "describe the task here"


def suggest_config(found: dict) -> dict | None:
    """A config `convert` accepts as it is, or None when the log has no camera to build one on."""
    topics = found["topics"]
    images = {t: r for t, r in topics.items() if "image" in r and "error" not in r["image"] and r["count"]}
    if not images:
        return None
    taken: set[str] = set()
    cameras = {_camera_name(t, taken): {"topic": t} for t in sorted(images)}
    rates = [r["rate_hz"] for r in images.values() if r["rate_hz"]]
    rate = max(1, int(round(min(rates) / 2))) if rates else 10
    # measured joint states before commanded ones (/command/..., /cmd_...): the state is what the robot reports
    joint_topics = dict(sorted(((t, r) for t, r in topics.items() if r.get("joints") and r["count"]),
                               key=lambda tr: (bool(re.search(r"command|cmd|target|goal", tr[0], re.I)), tr[0])))
    config = {"embodiment": "franka_fr3_joint", "rate_hz": rate,
              "time": "header" if all(r["header_stamps"] for r in images.values()) else "log",
              "tolerance_ms": 50, "instruction": _instruction(found),
              "cameras": dict(cameras, resize=[224, 224]), "state": [], "action": {"from": "next_state"},
              "split": {"gap_s": 1.0}}
    fr3 = None
    for t, r in joint_topics.items():
        arm = sorted((j for j in r["joints"] if re.search(r"joint[1-7]$", j) and "finger" not in j),
                     key=lambda j: j[-1])
        if len(arm) == 7:
            fr3 = (t, arm)
            break
    grippers = [t for t, r in topics.items() if "gripper" in t.lower() and r["count"]
                and r["msgtype"] in ("std_msgs/Float64", "std_msgs/Float32", "std_msgs/Bool")]
    if fr3 and grippers:
        config["state"] = [{"topic": fr3[0], "joints": fr3[1]},
                           {"topic": grippers[0], "field": "data", "binarize": 0.04}]
    elif joint_topics:
        t, r = next(iter(joint_topics.items()))
        config["state"] = [{"topic": t, "joints": r["joints"]}]
        config["embodiment"] = "EDIT_ME.json"  # a spec with len(joints) state dims; see `dustdata embodiments`
    else:
        return None
    if config["embodiment"].endswith(".json"):
        return config
    schemas.validate(config, "topic_map")
    return config


def probe(srcs, typestore: str = "ROS2_HUMBLE", as_json: bool = False, write_config: str | None = None) -> int:
    sources = _sources(srcs)
    if not sources:
        raise ConvertError(f"no MCAP files or rosbags in {' '.join(map(str, srcs))}")
    results = []
    for path, kind in sources:
        try:
            results.append(probe_one(path, kind, typestore))
        except ConvertError as exc:  # one unreadable log does not hide the others
            results.append({"path": str(path), "kind": kind, "error": str(exc)})
    failed = sum("error" in r for r in results)
    if write_config:
        config = next((r["suggested_config"] for r in results if r.get("suggested_config")), None)
        if config is None:
            raise ConvertError("no log here has a camera and a joint-state topic to suggest a config from")
        Path(write_config).write_text(yaml.safe_dump(config, sort_keys=False, default_flow_style=None))
    if as_json:
        print(json.dumps(results, indent=2))
        return 1 if failed else 0
    # Wide when piped (a file or a pager): topic and type names are long.
    console = Console() if sys.stdout.isatty() else Console(width=200)
    for r in results:
        if "error" in r:
            console.print(f"[red]cannot read[/] {r['error']}", highlight=False)
            continue
        table = Table(title=f"{r['path']} ({r['kind']})", title_justify="left", show_edge=False)
        for col in ("topic", "type", "enc", "count", "rate Hz", "span s", "image / joints"):
            table.add_column(col, justify="right" if col in ("count", "rate Hz", "span s") else "left")
        for topic, t in r["topics"].items():
            span = f"{t['end_s'] - t['start_s']:.2f}" if t["start_s"] is not None else "-"
            extra = t.get("error", "")
            if "image" in t:
                im = t["image"]
                extra = im.get("error") or f"{im['width']}x{im['height']} {im['encoding']}"
            elif "joints" in t:
                extra = ", ".join(t["joints"])
            table.add_row(topic, t["msgtype"], t["encoding"], str(t["count"]),
                          f"{t['rate_hz']:.2f}" if t["rate_hz"] else "-", span, extra)
        console.print(table)
        for note in r["notes"]:
            console.print(f"[yellow]note:[/] {note}")
        if r["metadata"]:
            console.print("metadata: " + ", ".join(f"{k}={v}" for k, v in sorted(r["metadata"].items())))
        config = r["suggested_config"]
        if config is None:
            console.print("no suggested config: convert needs at least one camera topic and a joint-state topic")
        else:
            console.print(f"\n# suggested config for {r['path']} (check instruction and embodiment):")
            print(yaml.safe_dump(config, sort_keys=False, default_flow_style=None), end="")
        console.print()
    if failed:
        print(f"dustdata: {failed} of {len(results)} logs could not be read", file=sys.stderr)
    return 1 if failed else 0
