"""bench/reproduce.py's claims: differences paired by seed, their intervals and the verdicts."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import reproduce  # noqa: E402


def ev(rate: float, seed: int) -> dict:
    return {"overall": rate, "pick_place": rate, "open_close": rate, "other": rate, "latency_ms": 10.0, "nfe": 4,
            "train_action_loss": 0.1, "seed": seed}


def rows(dust, groot, flare, seeds=(0, 1, 2)) -> dict:
    return {"main": {"dust": [ev(r, s) for r, s in zip(dust, seeds)],
                     "groot_dit": [ev(r, s) for r, s in zip(groot, seeds)],
                     "flare": [ev(r, s) for r, s in zip(flare, seeds)]}}


def test_a_claim_is_reproduced_only_when_every_difference_is_above_zero():
    res = rows([0.50, 0.60, 0.55], [0.20, 0.25, 0.30], [0.30, 0.35, 0.32])
    first = reproduce.claims(res)[0]
    assert first["verdict"] == "reproduced"
    d = first["differences"][0]
    assert d["n"] == 3 and d["mean"] == pytest.approx(0.30) and 0 < d["lo"] < d["mean"] < d["hi"]
    # one comparison inside the noise: the claim is not reproduced
    res = rows([0.50, 0.60, 0.55], [0.20, 0.25, 0.30], [0.55, 0.50, 0.60])
    assert reproduce.claims(res)[0]["verdict"] == "unresolved"


def test_a_difference_below_zero_contradicts_and_one_seed_resolves_nothing():
    res = rows([0.10, 0.12, 0.11], [0.40, 0.45, 0.42], [0.05, 0.02, 0.04])
    assert reproduce.claims(res)[0]["verdict"] == "contradicted"
    one = rows([0.9], [0.1], [0.1], seeds=(0,))
    c = reproduce.claims(one)[0]
    assert c["verdict"] == "unresolved" and c["differences"][0]["lo"] is None
    # rows that have not run at all
    assert all(c["verdict"] == "unresolved" for c in reproduce.claims({}))


def test_differences_pair_the_seeds_both_rows_finished_across_tables():
    res = rows([0.5, 0.5, 0.5], [0.20, 0.30, 0.25], [0.3, 0.3, 0.3])
    # zero vision finished seeds 1 and 2 only: paired with groot_dit's seeds 1 and 2
    res["zero_vision"] = {"zero vision steps": [ev(0.40, 1), ev(0.45, 2)]}
    zero = reproduce.claims(res)[5]
    assert zero["claim"].startswith("With zero vision")
    d = zero["differences"][0]
    assert d["n"] == 2 and d["mean"] == pytest.approx(((0.40 - 0.30) + (0.45 - 0.25)) / 2)


def test_the_noise_claim_reads_the_error_per_level_and_the_report_prints_every_claim():
    res = rows([0.5, 0.6, 0.55], [0.2, 0.25, 0.3], [0.3, 0.35, 0.32])
    res["noise_mse"] = {"dust": [{"0.0": 0.090 + s / 1000, "1.0": 0.095 + s / 1000, "seed": s} for s in range(3)]}
    noise = reproduce.claims(res)[6]
    assert noise["verdict"] == "reproduced" and noise["differences"][0]["mean"] == pytest.approx(0.005)
    text = "\n".join(reproduce.claims_markdown(res))
    assert text.count("| **") == len(reproduce.CLAIMS)
    assert "dust - groot_dit | 3 | +30.0 [" in text and "noise 1.0 - 0.0 | 3 | +0.0050" in text
    assert "zero vision steps - groot_dit (main) | 0 | - |" in text


def test_a_run_of_some_rows_prepares_only_the_datasets_those_rows_use(tmp_path):
    repro = reproduce.Repro(tmp_path, seeds=1, steps=None, episodes=1, workers=1, quick=True, collect=True)
    assert set(repro.data(["main"])) == {"robot"}
    assert set(repro.data(["main", "scaling"])) == {"robot"}
    assert set(repro.data(["pretrain"])) == {"video", "robot_few"}
    assert set(repro.data(["joint", "noise_mse"])) == {"robot", "arm", "human", "robot_few"}
    assert set(reproduce.ROW_SOURCES) == set(reproduce.ROWS)   # every row says what it reads


def test_pretrain_alone_records_and_trains_nothing_of_the_robots(tmp_path, monkeypatch):
    prepared, trained = [], []
    monkeypatch.setattr(reproduce, "prepare", lambda out, s, srcs: prepared.append(set(srcs)) or
                        {name: out / "data" / name for name in srcs})
    monkeypatch.setattr(reproduce.Repro, "train", lambda self, name, seed, data, **kw: trained.append(name) or None)
    repro = reproduce.Repro(tmp_path, seeds=2, steps=None, episodes=1, workers=1, quick=True)
    assert repro.run(["pretrain"]) == {"pretrain": {}}   # every run None: nothing enters the table
    assert prepared == [{"video", "robot_few"}]
    assert trained == ["pretrain-video", "dust-few-pretrained", "dust-few"] * 2   # per seed; no dust-robot
    trained.clear()
    repro.run(["main"])
    assert trained[:3] == ["dust-robot", "groot_dit-robot", "flare-robot"]


def test_the_scaling_row_evaluates_each_distinct_setting_once(tmp_path, monkeypatch):
    evals = []
    monkeypatch.setattr(reproduce, "prepare", lambda out, s, srcs: {name: out / "data" / name for name in srcs})
    monkeypatch.setattr(reproduce.Repro, "train", lambda self, name, seed, data, **kw: tmp_path / f"{name}-s{seed}")
    monkeypatch.setattr(reproduce.Repro, "eval", lambda self, run, tag, n_a=4, q=1, zero_vision=False:
                        evals.append((tag, n_a, q, zero_vision)) or {"overall": 0.5})
    res = reproduce.Repro(tmp_path, seeds=1, steps=None, episodes=1, workers=1, quick=True).run(["scaling", "zero_vision"])
    settings = {}
    for tag, *setting in evals:   # one tag, one setting: a tag read twice is the same evaluation
        assert settings.setdefault(tag, setting) == setting
    assert settings == {"default": [4, 1, False], "async-16": [4, 4, False], "sync-16": [16, 1, False],
                        "async-32": [4, 8, False], "sync-32": [32, 1, False], "zero-vision": [4, 1, True]}
    assert len(res["scaling"]) == 6 and res["zero_vision"]["zero vision steps"][0]["seed"] == 0


def test_a_run_of_some_rows_reports_the_finished_results_of_the_others_too(tmp_path, monkeypatch):
    def run(self, rows_asked, on_progress=lambda res: None):
        if self.collect:   # what OUT holds of the rows not asked for: main's, finished by another invocation
            return {r: (rows([0.6, 0.5, 0.7], [0.4, 0.3, 0.5], [0.3, 0.3, 0.4])["main"] if r == "main" else {})
                    for r in rows_asked}
        res = {"scaling": {"async N_A=4 N_o=4": [ev(0.5, 0)]}}
        on_progress(res)
        return res

    monkeypatch.setattr(reproduce.Repro, "run", run)
    report = tmp_path / "R.md"
    assert reproduce.main(["--out", str(tmp_path), "--rows", "scaling", "--quick", "--report", str(report)]) == 0
    text = report.read_text()
    assert "## 1. DUST vs GR00T-style DiT" in text and "## 3. Test-time scaling" in text
    assert "dust - groot_dit | 3 | +20.0 [" in text   # claim 1 from the collected main row
