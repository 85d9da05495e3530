"""bench/diagnose.py's data: the ladder's own 25 demos per task and the extra demos after them, whatever the
demo records (pipelines/demo.py FULL)."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import diagnose  # noqa: E402


def test_the_ladder_records_its_own_demos_and_the_extra_ones_never_share_seeds(monkeypatch, tmp_path):
    asked = {}

    def prepare(out, sizes, srcs):
        asked.update(srcs)
        return {name: tmp_path / name for name in srcs}

    monkeypatch.setattr(diagnose, "prepare", prepare)
    monkeypatch.setattr(diagnose, "privileged", lambda src, dst, binding=False: dst)
    diagnose.data(tmp_path)
    diagnose.more_demos(tmp_path, 400)
    assert diagnose.DEMOS == 25 and diagnose.FULL.robot_episodes != 25   # the demo's own count is another
    seeds = {name: range(s.seed, s.seed + s.episodes) for name, s in asked.items()}
    assert seeds["robot"] == range(0, 25) and seeds["robot_more"] == range(25, 100)
    assert seeds["robot_more300"] == range(100, 400)
    assert all(s.episodes > 0 for s in asked.values())
    names = list(seeds)
    for i, a in enumerate(names):   # 400 distinct layouts per task
        for b in names[i + 1:]:
            assert not set(seeds[a]) & set(seeds[b]), (a, b)
