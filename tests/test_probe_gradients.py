"""bench/probe_gradients.py: every DUST parameter falls in one group, and the streams' own weights in theirs."""
from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import pytest

from dust_model import build, preset

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from probe_gradients import GROUPS, group_of  # noqa: E402


def test_every_dust_parameter_has_one_group_and_the_streams_split_evenly():
    model = build("dust", replace(preset("tiny"), cond_layers=1, cond_aux=1.0))
    count = dict.fromkeys(GROUPS, 0)
    mm = {"action_stream": 0, "vision_stream": 0}
    for name, p in model.named_parameters():
        g = group_of(name)
        count[g] += p.numel()
        if name.startswith("mmdit.") and g in mm:
            mm[g] += p.numel()
    assert all(count.values()), count
    # each MMDiT block has one copy of its per-stream weights for each stream; the shared kv goes to the condition
    assert mm["action_stream"] == mm["vision_stream"] > 0
    assert group_of("mmdit.0.attn.kv.weight") == "condition"
    assert group_of("mmdit.1.attn.proj.0.kv.weight") == "action_stream"
    assert group_of("mmdit.1.attn.proj.1.kv.weight") == "vision_stream"
    with pytest.raises(ValueError):
        group_of("something.else")
