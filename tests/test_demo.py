"""`dustdata demo --quick`: every stage of the toolkit runs end to end and leaves valid output."""
import json
import os
import subprocess
import sys
from pathlib import Path

from dustdata.cli import main
from pipelines import checkpoint

REPO = Path(__file__).resolve().parents[1]


def test_quick_demo_runs_every_stage(tmp_path):
    out = tmp_path / "demo"
    env = dict(os.environ, MUJOCO_GL="egl", DUSTDATA_QUIET="1")
    proc = subprocess.run([sys.executable, "-m", "dustdata.cli", "demo", "--quick", "--out", str(out)], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    for name, embodiment in (("robot", "dustbench_cartesian"), ("video", "video_only"), ("human", "human_hands_fourier")):
        data = out / "data" / name
        assert main(["validate", str(data)]) == 0
        manifest = json.loads((data / "manifest.json").read_text())
        assert list(manifest["embodiments"]) == [embodiment] and manifest["embedder"]["backend"] == "tiny"
    run = out / "runs" / "finetune"
    meta = checkpoint.load_meta(checkpoint.resolve(run))
    assert meta["stage"] == "finetune" and (run / "loss.png").stat().st_size > 0
    assert not (out / "runs" / "pretrain").exists()   # one run from scratch (note 74)
    mixture = [e["path"] for e in json.loads((run / "run.json").read_text())["config"]["data"]]
    assert mixture == [str(out / "data" / n) for n in ("robot", "robot")]   # the robot alone (note 75)
    assert [e.get("starts") for e in json.loads((run / "run.json").read_text())["config"]["data"]] == [None, 4]
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert all(r["loss_action"] > 0 and r["loss_wm"] > 0 for r in rows)
    results = json.loads((out / "eval" / "results.json").read_text())
    episodes = [e for s in results["settings"] for e in s["episodes"]]
    assert episodes and all(e["steps"] > 0 for e in episodes)
    report = (out / "report.md").read_text()
    assert "| setting |" in report and "contact_sheet.png" in report and (out / "contact_sheet.png").exists()
