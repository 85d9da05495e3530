"""bench/which_object.py: which object a policy's gripper goes to, and for the picks how far it gets."""
from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
import which_object  # noqa: E402


def test_the_expert_reaches_holds_and_carries_the_named_cube_and_presses_the_named_button():
    report = which_object.which("expert", tasks=("pick_place_bowl", "stack_cube", "press_button"), episodes=1)
    for task in ("pick_place_bowl", "stack_cube"):
        t = report["tasks"][task]
        assert t["target"] == 1 and t["successes"] == 1
        f = t["funnel"]
        assert (f["reached"], f["closed"], f["held"], f["over_goal"], f["successes"]) == (1, 1, 1, 1, 1)
        assert 0 <= f["first_close_cm_median"] < 1.5   # the expert closes over the cube's centre
        assert 1.0 < f["first_close_z_cm_median"] < 3.5   # at the cube's half height (2 cm), give or take the fingers
        ep = t["episodes"][0]["funnel"]
        assert ep["held"] and ep["over_goal"] and ep["first_close_cm"] == f["first_close_cm_median"]
        # it lets go over the goal (a stack needs 2 cm), after it came over it
        assert f["released"] == 1 and 0 <= ep["release_cm"] == f["release_cm_median"] < 2.0
        assert 0 < ep["over_goal_step"] == f["over_goal_step_median"] < t["episodes"][0]["steps"]
        # the cube let go on top of the bottom cube (6 cm up) for a stack, in the bowl (below 4 cm) for the bowl
        assert 5.0 < ep["release_z_cm"] < 7.0 if task == "stack_cube" else ep["release_z_cm"] < 4.0
    press = report["tasks"]["press_button"]
    assert press["target"] == 1 and press["successes"] == 1 and "funnel" not in press
