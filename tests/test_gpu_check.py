"""bench/gpu_check.py: every GPU path's code runs at tiny sizes on CPU and records itself, ready for a GPU."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


def gpu_check():
    spec = importlib.util.spec_from_file_location("gpu_check", REPO / "bench" / "gpu_check.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_check_runs_at_tiny_sizes_and_writes_its_lines(tmp_path, capsys):
    gc = gpu_check()
    results = tmp_path / "RESULTS.md"
    results.write_text("# Results\n\nearlier text\n")
    argv = ["--tiny", "--device", "cpu", "--no-compile", "--out", str(tmp_path / "gc.json"), "--results", str(results)]
    assert gc.main(argv) == 0
    out = json.loads((tmp_path / "gc.json").read_text())
    assert set(out["checks"]) == set(gc.CHECKS) and not [n for n, v in out["checks"].items() if "error" in v]
    c = out["checks"]
    assert c["embed"]["images_per_s"] > 0 and c["train"]["dust"]["eager_ms"] > 0 and c["train"]["groot_dit"]["params"] > 0
    assert c["latency"]["dust"]["eager_ms"] > 0 and c["ddp"]["backend"] == "gloo" and c["ddp"]["ok"]
    assert c["vlm"]["architecture"] == "Idefics3ForConditionalGeneration" and c["vlm"]["conditions_per_s"] > 0
    text = results.read_text()
    assert text.startswith("# Results\n\nearlier text\n") and text.count(gc.MARK_BEGIN) == 1
    for word in ("embed:", "train step dust", "train step groot_dit", "4-step action latency", "DDP (gloo", "VLM condition"):
        assert word in text
    assert gc.main(argv + ["--checks", "ddp"]) == 0   # a rerun replaces the section, never appends a second
    assert results.read_text().count(gc.MARK_BEGIN) == 1 and "VLM condition" not in results.read_text()


def test_a_failing_check_is_recorded_and_the_others_still_run(tmp_path, monkeypatch):
    gc = gpu_check()

    def broken(*_):
        raise RuntimeError("no such kernel")
    monkeypatch.setitem(gc.CHECKS, "embed", broken)
    assert gc.main(["--tiny", "--device", "cpu", "--no-compile", "--checks", "embed,ddp", "--out",
                    str(tmp_path / "gc.json")]) == 1
    out = json.loads((tmp_path / "gc.json").read_text())["checks"]
    assert out["embed"]["error"] == "RuntimeError: no such kernel" and out["ddp"]["ok"]


def test_without_cuda_the_full_check_says_so(capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the full check would run")
    assert gpu_check().main([]) == 2
    assert "CUDA is not available" in capsys.readouterr().err
