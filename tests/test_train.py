"""pipelines/train.py: stages, init_from, exact resume, DDP on 2 CPU ranks, refusals."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pipelines import checkpoint
from pipelines.config import ConfigError, load
from pipelines.train import CheckpointMismatch, Trainer, TrainError, main, param_groups
from test_pipeline_data import build

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("train-data")

    class D:
        franka = build(root / "franka", episodes=4, frames=16)
        video = build(root / "video", "video_only", episodes=3, frames=16)
    return D


def config(tmp_path, data_paths, **kw):
    base = {"out": str(tmp_path / "run"), "model": "dust", "preset": "tiny", "steps": 6, "batch_size": 6,
            "num_workers": 0, "log_every": 100, "ckpt_every": 2, "max_state_dim": 8, "max_action_dim": 8,
            "data": [{"path": str(p)} for p in data_paths]}
    return load(base={**base, **kw})


def metrics(run: Path) -> list[dict]:
    return [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]


class Killed(Exception):
    pass


def test_resume_gives_the_losses_of_an_unbroken_run(data, tmp_path, monkeypatch):
    kw = dict(grad_accum=2, ema=0.9, steps=6, ckpt_every=2)
    unbroken = config(tmp_path / "a", [data.franka, data.video], **kw)
    Trainer(unbroken).fit()

    broken = config(tmp_path / "b", [data.franka, data.video], **kw)
    real_step = Trainer.train_step

    def dies_after_5(self, it):
        if self.step == 5:
            raise Killed   # after the step-4 checkpoint and one more logged step, as a kill -9 would
        return real_step(self, it)

    monkeypatch.setattr(Trainer, "train_step", dies_after_5)
    with pytest.raises(Killed):
        Trainer(broken).fit()
    monkeypatch.setattr(Trainer, "train_step", real_step)
    assert [c.name for c in checkpoint.checkpoints(Path(broken.out))] == ["ckpt-0000002", "ckpt-0000004"]
    with pytest.raises(ConfigError, match="--resume"):
        Trainer(broken)
    Trainer(broken, resume=True).fit()

    a, b = metrics(Path(unbroken.out)), metrics(Path(broken.out))
    assert [m["step"] for m in b] == [1, 2, 3, 4, 5, 6]
    for x, y in zip(a, b):
        assert x["loss"] == y["loss"] and x["loss_action"] == y["loss_action"] and x["loss_wm"] == y["loss_wm"]
    wa = checkpoint.load_weights(Path(unbroken.out) / "ckpt-0000006", ema=True)
    wb = checkpoint.load_weights(Path(broken.out) / "ckpt-0000006", ema=True)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert (Path(broken.out) / "loss.png").stat().st_size > 0
    run = json.loads((Path(broken.out) / "run.json").read_text())
    assert set(run["manifests_sha256"]) == {str(data.franka), str(data.video)}


def test_pretrain_on_video_then_finetune_with_fresh_heads(data, tmp_path, caplog):
    cams = {"cameras": ["side", "wrist", "image"]}   # one layout for both stages
    pre = config(tmp_path / "pre", [data.video], stage="pretrain", steps=3, **cams)
    Trainer(pre).fit()
    rows = metrics(Path(pre.out))
    assert all(r["loss_action"] == 0 for r in rows) and all(r["loss_wm"] > 0 for r in rows)
    meta = checkpoint.load_meta(checkpoint.resolve(pre.out))
    assert meta["trained_embodiment_ids"] == [0]

    ft = config(tmp_path / "ft", [data.franka], init_from=pre.out, steps=2, **cams)
    with caplog.at_level("WARNING", logger="dustdata.train"):
        trainer = Trainer(ft)
    assert "fresh per-embodiment layers for ids [1]" in caplog.text
    pretrained = checkpoint.load_weights(checkpoint.resolve(pre.out))
    now = trainer.model.state_dict()
    assert torch.equal(now["mmdit.0.ff.0.0.weight"], pretrained["mmdit.0.ff.0.0.weight"])
    slot = "enc.action.w1.weight"
    assert torch.equal(now[slot][0], pretrained[slot][0]) and not torch.equal(now[slot][1], pretrained[slot][1])
    trainer.fit()
    assert all(r["loss_action"] > 0 for r in metrics(Path(ft.out)))

    wide = config(tmp_path / "wide", [data.franka], init_from=pre.out, arch={"width": 64}, **cams)
    with pytest.raises(CheckpointMismatch, match="incompatible model .*width 32 vs 64"):
        Trainer(wide)
    other = config(tmp_path / "other", [data.franka], init_from=pre.out, model="flare", **cams)
    with pytest.raises(CheckpointMismatch, match="a dust model, this run trains flare"):
        Trainer(other)


def test_nan_loss_stops_with_the_step_and_batch_and_keeps_the_checkpoint(data, tmp_path, monkeypatch):
    cfg = config(tmp_path, [data.franka], ckpt_every=1, steps=4)
    trainer = Trainer(cfg)
    real = trainer.model.loss

    def loss(batch, generator=None):
        total, parts = real(batch, generator)
        return (total * float("nan"), parts) if trainer.step == 2 else (total, parts)

    trainer.model.loss = loss
    with pytest.raises(TrainError, match=r"step 3: loss is nan on batch \w+_\d{6}"):
        trainer.fit()
    assert [c.name for c in checkpoint.checkpoints(Path(cfg.out))] == ["ckpt-0000001", "ckpt-0000002"]


def test_config_refusals(data, tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(f'batchsize = 4\n[[data]]\npath = "{data.franka}"\n')
    with pytest.raises(ConfigError, match="unknown config key 'batchsize'; did you mean 'batch_size'"):
        load(path)
    path.write_text(f'[[data]]\npath = "{data.franka}"\n')
    with pytest.raises(ConfigError, match="did you mean 'arch.width'"):
        load(path, ["arch.widht=64"])
    assert load(path, ["arch.width=64", "steps=7", "data.0.weight=2.5"]).arch == {"width": 64}
    with pytest.raises(ConfigError, match="groot_dit has none"):
        load(path, ["stage=pretrain", "model=groot_dit"])
    with pytest.raises(ConfigError, match="no \\[\\[data\\]\\]"):
        load(base={})
    with pytest.raises(ConfigError, match="max_state_dim"):
        Trainer(config(tmp_path, [data.video], stage="pretrain", max_state_dim=0, max_action_dim=0))
    assert main([str(path), "--set", "model=nope"]) == 2


def test_no_weight_decay_on_biases_and_norms():
    from dust_model import build, preset

    model = build("dust", preset("tiny"))
    groups = param_groups(model, 1e-5)
    plain = {id(p) for p in groups[1]["params"]}
    for name, p in model.named_parameters():
        assert (id(p) in plain) == (name.endswith("bias") or "norm" in name or p.dim() < 2), name
    assert groups[0]["weight_decay"] == 1e-5 and groups[1]["weight_decay"] == 0


def test_two_cpu_ranks_under_torchrun(data, tmp_path):
    path = tmp_path / "ddp.toml"
    path.write_text(f'out = "{tmp_path / "run"}"\npreset = "tiny"\nsteps = 3\nbatch_size = 4\nnum_workers = 0\n'
                    f'max_state_dim = 8\nmax_action_dim = 8\n[[data]]\npath = "{data.franka}"\n')
    env = dict(os.environ, OMP_NUM_THREADS="1", DUSTDATA_QUIET="1")
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
                           "29561", "-m", "pipelines.train", str(path)], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    r0, r1 = summary["ranks"]
    assert r0["params_sha256"] == r1["params_sha256"], "DDP ranks' weights diverged"
    assert set(r0["first_keys"]).isdisjoint(r1["first_keys"]), "both ranks read the same samples"
    assert [c.name for c in checkpoint.checkpoints(tmp_path / "run")] == ["ckpt-0000003"]


def test_a_corrupt_shard_mid_training_is_skipped_counted_and_training_goes_on(data, tmp_path):
    import shutil

    root = tmp_path / "franka"
    shutil.copytree(data.franka, root)
    bad = root / "shards" / "shard-000001.tar"
    bad.write_bytes(bad.read_bytes()[:5000])
    cfg = config(tmp_path, [root], steps=8)
    Trainer(cfg).fit()
    rows = metrics(Path(cfg.out))
    assert [r["step"] for r in rows] == list(range(1, 9)) and all(math.isfinite(r["loss"]) for r in rows)
    assert rows[-1]["corrupt_shards"] >= 1
    assert json.loads((Path(cfg.out) / "summary.json").read_text())["corrupt_shards"] >= 1


def test_the_loader_workers_end_with_fit(data, tmp_path):
    """bench/reproduce.py trains many runs in one process: each fit's DataLoader workers must not outlive it."""
    import multiprocessing

    before = set(multiprocessing.active_children())
    trainer = Trainer(config(tmp_path, [data.franka], steps=3, num_workers=2))
    trainer.fit()
    assert set(multiprocessing.active_children()) <= before   # while the trainer is still referenced


def test_an_init_from_run_starts_its_ema_from_the_loaded_weights(data, tmp_path):
    cams = {"cameras": ["side", "wrist", "image"]}   # one layout for both stages
    pre = config(tmp_path / "pre", [data.video], stage="pretrain", steps=2, **cams)
    Trainer(pre).fit()
    trainer = Trainer(config(tmp_path / "ft", [data.franka], init_from=pre.out, ema=0.999, steps=2, **cams))
    for k, v in trainer.model.state_dict().items():
        torch.testing.assert_close(trainer.ema[k], v, rtol=0, atol=0)
    pretrained = checkpoint.load_weights(checkpoint.resolve(pre.out))
    assert torch.equal(trainer.ema["mmdit.0.ff.0.0.weight"], pretrained["mmdit.0.ff.0.0.weight"])


def test_the_ema_forgets_the_initialization_at_the_warmed_up_rate(data, tmp_path):
    trainer = Trainer(config(tmp_path, [data.franka], ema=0.999, steps=3))
    init = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    it = iter(trainer.loader)
    trainer.train_step(it)   # step 0: decay min(0.999, 1/10) = 0.1, so the average is mostly the new weights
    for k, v in trainer.model.state_dict().items():
        if v.dtype.is_floating_point:
            torch.testing.assert_close(trainer.ema[k], 0.1 * init[k] + 0.9 * v)
    before = {k: v.clone() for k, v in trainer.ema.items()}
    trainer.train_step(it)   # step 1: 2/11
    for k, v in trainer.model.state_dict().items():
        if v.dtype.is_floating_point:
            torch.testing.assert_close(trainer.ema[k], 2 / 11 * before[k] + 9 / 11 * v)


def test_cpu_bf16_autocasts_the_step_and_keeps_float32_weights(data, tmp_path, monkeypatch):
    plain = config(tmp_path / "fp32", [data.franka], steps=2, ckpt_every=2)
    Trainer(plain).fit()
    cfg = config(tmp_path / "bf16", [data.franka], steps=2, ckpt_every=2, cpu_bf16=True)
    trainer = Trainer(cfg)
    seen = []
    real = torch.nn.functional.linear

    def records(x, w, b=None):   # what the matmuls run in
        out = real(x, w, b)
        seen.append(out.dtype)
        return out

    monkeypatch.setattr(torch.nn.functional, "linear", records)
    trainer.fit()
    monkeypatch.undo()
    a, b = metrics(Path(plain.out)), metrics(Path(cfg.out))
    assert all(math.isfinite(m["loss"]) for m in b)
    assert torch.bfloat16 in seen
    assert a[0]["loss"] != b[0]["loss"]   # the same batch and noise, computed in bfloat16
    assert all(v.dtype == torch.float32 for v in checkpoint.load_weights(Path(cfg.out) / "ckpt-0000002").values()
               if v.is_floating_point())


def test_cpu_bf16_warns_on_a_cpu_without_bf16_instructions(data, tmp_path, monkeypatch, caplog):
    import pipelines.train as train

    monkeypatch.setattr(train, "cpu_bf16_support", lambda: False)
    with caplog.at_level("WARNING", logger="dustdata.train"):
        Trainer(config(tmp_path / "emulated", [data.franka], steps=1, cpu_bf16=True))
    assert any("without bf16 instructions" in r.getMessage() for r in caplog.records)
    caplog.clear()
    with caplog.at_level("WARNING", logger="dustdata.train"):
        Trainer(config(tmp_path / "fp32", [data.franka], steps=1))
    assert not any("bf16" in r.getMessage() for r in caplog.records)
