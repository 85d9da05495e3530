"""arch.cond_aux: the action chunk regressed from the condition alone (encoders.Encoders._cond_regression), as an
auxiliary loss beside the flow loss: what it regresses from, that its gradient reaches the condition encoder from
the first step, that it is training-only, and a run with it (the Policy, init_from either way)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dust_model import build as build_model, preset
from dust_model.flow import action_mse
from pipelines.config import load
from pipelines.policy import Policy
from pipelines.train import Trainer
from test_cond_film import acts_on_a_sample, condition, layout, loss_batch
from test_pipeline_data import build


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return build(tmp_path_factory.mktemp("aux") / "franka", episodes=2, frames=12)


def batch_of(cfg, seed: int = 2) -> dict:
    cond, mask = condition(layout(cfg), np.random.default_rng(seed).normal(size=(2, 10)).astype(np.float32), 3)
    return loss_batch(cfg, cond, mask)


@pytest.mark.parametrize("name", ["dust", "groot_dit", "flare"])
def test_the_aux_loss_is_the_chunk_regressed_from_the_mean_text_token_and_is_added_with_its_weight(name):
    cfg = preset("tiny", vision_dim=8, cond_dim=8 + 10 + 3, cond_aux=0.5)
    torch.manual_seed(0)
    model = build_model(name, cfg)
    batch = batch_of(cfg)
    total, parts = model.loss(batch, torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    plain = build_model(name, preset("tiny", vision_dim=8, cond_dim=8 + 10 + 3))
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("enc.cond_aux.")})
    ref_total, ref_parts = plain.loss(batch, torch.Generator().manual_seed(0))
    # what it regresses from: the condition's output, averaged over the text tokens (the last source channel)
    out = model.enc.condition(batch)
    text = (batch["cond_mask"] & (batch["cond"][..., -1] > 0.5))[..., None].float()
    assert text.sum() == 3 * 2   # two text tokens per sample
    pred = model.enc.cond_aux((out * text).sum(1) / text.sum(1)).view_as(batch["action"])
    want = action_mse(pred, batch["action"], batch["action_mask"])
    torch.testing.assert_close(model.enc.cond_regression(batch["cond"], batch["cond_mask"], out), pred)
    torch.testing.assert_close(parts["cond_bc"], want)
    torch.testing.assert_close(model.enc._cond_aux, want)   # the pass above left it for the next loss: clear it
    model.enc.with_aux(torch.zeros(()), {})
    torch.testing.assert_close(total, ref_total + 0.5 * want)
    assert {k: v for k, v in parts.items() if k != "cond_bc"}.keys() == ref_parts.keys()
    model.eval()   # training-only: an evaluation pass leaves nothing behind for a later loss
    with torch.no_grad():
        model.enc.condition(batch)
    assert model.enc._cond_aux is None
    with pytest.raises(ValueError, match="no condition regression head"):
        plain.enc.cond_regression(batch["cond"], batch["cond_mask"], out)


def only_the_first_sample_counts(cfg, member: str, rest, first, **also) -> tuple:
    """A batch whose `member` is `first` for its first sample and `rest` for the others (and the members `also`
    for every sample), which leaves only the first counting in the regression: its loss must be the masked MSE of
    that sample's chunk alone."""
    torch.manual_seed(0)
    model = build_model("dust", cfg)
    batch = {**batch_of(cfg), **also}
    batch[member] = torch.full((len(batch["cond"]),), rest)
    batch[member][0] = first
    out = model.enc.condition(batch)
    pred = model.enc.cond_regression(batch["cond"], batch["cond_mask"], out)
    mk = batch["action_mask"].clone()
    mk[1:] = False
    torch.testing.assert_close(model.enc._cond_aux, action_mse(pred, batch["action"], mk))
    model.enc.with_aux(torch.zeros(()), {})
    return model, batch


def test_cond_aux_starts_counts_only_the_first_steps_of_an_episode():
    cfg = preset("tiny", vision_dim=8, cond_dim=8 + 10 + 3, cond_aux=1.0, cond_aux_starts=4)
    # the first sample is a decision (step 2), the others are not (step 9)
    model, batch = only_the_first_sample_counts(cfg, "t", 9, 2)
    with pytest.raises(ValueError, match="needs `t`"):
        model.enc.condition({k: v for k, v in batch.items() if k != "t"})
    with pytest.raises(ValueError, match="only with cond_aux > 0"):
        preset("tiny", cond_aux_starts=4)


def test_cond_aux_keyframes_weights_each_samples_regression(data, tmp_path):
    # the trainer's keyframe weights: 3 for the first sample, 0 for the others
    cfg = preset("tiny", vision_dim=8, cond_dim=8 + 10 + 3, cond_aux=1.0)
    only_the_first_sample_counts(cfg, "cond_weight", 0.0, 3.0)
    # the trainer computes them from the mixture (pipelines/keyframes.py) and puts them in every batch
    base = {"preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0, "data": [{"path": str(data)}]}
    t = Trainer(load(base={**base, "out": str(tmp_path / "kf"), "arch": {"cond_aux": 0.5}, "cond_aux_keyframes": 1.0}))
    from pipelines.keyframes import keyframe_weights

    want, _ = keyframe_weights([str(data)], 1.0)
    assert t.cond_keyframes == want and t.keyframes is None   # the flow loss stays unweighted
    got, _ = t._batch(iter(t.loader))
    assert got["cond_weight"].tolist() == pytest.approx([want[k] for k in got["keys"]])
    t.fit()
    assert json.loads((tmp_path / "kf" / "run.json").read_text())["keyframes"]["cond_aux"]["power"] == 1.0
    from pipelines.config import ConfigError

    with pytest.raises(ConfigError, match="only with arch.cond_aux > 0"):
        load(base={**base, "out": "x", "cond_aux_keyframes": 1.0})


def test_cond_aux_events_counts_the_first_steps_after_every_gripper_change_too(data, tmp_path):
    # the batch's `since` (steps since the last decision point), when given, is what cond_aux_starts counts: every
    # sample is at its episode's step 0 here, and only the first is within 4 steps of a decision point
    cfg = preset("tiny", vision_dim=8, cond_dim=8 + 10 + 3, cond_aux=1.0, cond_aux_starts=4)
    only_the_first_sample_counts(cfg, "since", 9, 2, t=torch.zeros(len(batch_of(cfg)["cond"]), dtype=torch.long))
    # the trainer's decision points: each episode's start and each step whose gripper command differs from the step
    # before's (the fixture's first episode closes its gripper once, at step 10; the second never changes)
    from dustdata.samples import decode_npy
    from test_pipeline_data import members

    command = {}
    for key, m in members(data).items():
        meta = json.loads(m["meta.json"])
        command[(meta["episode"], meta["t"])] = (key, decode_npy(m["action.npy"])[0, -1] > 0.5)
    changes = [(ep, t) for (ep, t), (_, c) in command.items() if t and c != command[(ep, t - 1)][1]]
    assert len(changes) == 1 and changes[0][1] == 10
    base = {"preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0, "data": [{"path": str(data)}]}
    t = Trainer(load(base={**base, "out": str(tmp_path / "ev"), "cond_aux_events": True,
                           "arch": {"cond_aux": 0.5, "cond_aux_starts": 4}}))
    ep = changes[0][0]
    assert {step: t.since[key] for (e, step), (key, _) in command.items() if e == ep} == \
        {step: step if step < 10 else step - 10 for step in range(12)}
    assert all(t.since[key] == step for (e, step), (key, _) in command.items() if e != ep)
    got, _ = t._batch(iter(t.loader))
    assert got["since"].tolist() == [t.since[k] for k in got["keys"]]
    t.fit()
    summary = json.loads((tmp_path / "ev" / "run.json").read_text())["keyframes"]["cond_aux_events"]
    assert summary == {"samples": 24, "events": 1, "episodes": 2}
    from pipelines.config import ConfigError

    with pytest.raises(ConfigError, match="only with arch.cond_aux_starts > 0"):
        load(base={**base, "out": "x", "cond_aux_events": True, "arch": {"cond_aux": 0.5}})


def test_its_gradient_reaches_the_condition_encoder_at_the_first_step():
    """The flow loss reaches Phi_t only once the AdaLN-Zero gates open (step 2); the regression does at once."""
    base = dict(vision_dim=8, cond_dim=8 + 10 + 3, cond_layers=1)
    batch = batch_of(preset("tiny", **base))
    for aux, moves in ((0.0, False), (1.0, True)):
        torch.manual_seed(0)
        model = build_model("dust", preset("tiny", **base, cond_aux=aux))
        model.loss(batch, torch.Generator().manual_seed(0))[0].backward()
        grads = [p.grad for n, p in model.named_parameters() if n.startswith("enc.cond.")]
        assert any(g is not None and g.abs().sum() > 0 for g in grads) == moves


def test_a_run_with_it_acts_and_init_from_starts_or_drops_its_head(data, tmp_path):
    base = {"preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0, "data": [{"path": str(data)}]}
    Trainer(load(base={**base, "out": str(tmp_path / "plain")})).fit()
    Trainer(load(base={**base, "out": str(tmp_path / "with"), "arch": {"cond_aux": 0.5, "cond_aux_starts": 6}})).fit()
    rows = [line for line in (tmp_path / "with" / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all('"loss_cond_bc"' in r for r in rows)
    policy = Policy.load(tmp_path / "with")
    assert policy.cfg.cond_aux == 0.5 and policy.cfg.cond_aux_starts == 6   # the loader's batches carry `t`
    acts_on_a_sample(policy, data)
    # from a run without it: every weight that run has, the head fresh
    t = Trainer(load(base={**base, "out": str(tmp_path / "ft"), "arch": {"cond_aux": 0.5},
                           "init_from": str(tmp_path / "plain")}))
    head, got = Policy.load(tmp_path / "plain").model.state_dict(), t.model.state_dict()
    assert all(torch.equal(got[k], v) for k, v in head.items())
    assert any(k.startswith("enc.cond_aux.") for k in got)
    # from a run with it into one without: its head is dropped, the rest loads
    back = Trainer(load(base={**base, "out": str(tmp_path / "back"), "init_from": str(tmp_path / "with")}))
    src = Policy.load(tmp_path / "with").model.state_dict()
    assert all(torch.equal(v, src[k]) for k, v in back.model.state_dict().items())
    assert not any(k.startswith("enc.cond_aux.") for k in back.model.state_dict())


def test_cond_aux_embodiment_gives_each_embodiment_its_own_output_layer(data, tmp_path):
    cfg = preset("tiny", vision_dim=8, cond_dim=8 + 10 + 3, cond_aux=1.0, cond_aux_embodiment=True, num_embodiments=3)
    torch.manual_seed(0)
    model = build_model("dust", cfg)
    batch = {**batch_of(cfg), "embodiment": torch.tensor([0, 2, 0])}
    out = model.enc.condition(batch)
    head, last = model.enc.cond_aux[:-1], model.enc.cond_aux[-1]
    hidden = head((out * (batch["cond_mask"] & (batch["cond"][..., -1] > 0.5))[..., None]).sum(1) / 2)
    want = torch.stack([hidden[i] @ last.weight[e] + last.bias[e] for i, e in enumerate([0, 2, 0])])
    pred = model.enc.cond_regression(batch["cond"], batch["cond_mask"], out, batch["embodiment"])
    torch.testing.assert_close(pred, want.view_as(pred))
    # a sample's loss reaches only its own embodiment's slot of the output layer (the trunk is shared)
    model.enc.with_aux(torch.zeros(()), {})
    model.enc.condition({**batch, "embodiment": torch.tensor([2, 2, 2])})
    model.enc.with_aux(torch.zeros(()), {})[0].backward()
    assert last.weight.grad[2].abs().sum() > 0 and not last.weight.grad[[0, 1]].any()
    assert head[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="cond_aux_embodiment: only with cond_aux > 0"):
        preset("tiny", cond_aux_embodiment=True)
    # init_from a run with the shared head: the split one starts fresh, every other weight loads
    base = {"preset": "tiny", "steps": 2, "batch_size": 4, "num_workers": 0, "data": [{"path": str(data)}]}
    Trainer(load(base={**base, "out": str(tmp_path / "shared"), "arch": {"cond_aux": 0.5}})).fit()
    t = Trainer(load(base={**base, "out": str(tmp_path / "split"), "init_from": str(tmp_path / "shared"),
                           "arch": {"cond_aux": 0.5, "cond_aux_embodiment": True}}))
    src, got = Policy.load(tmp_path / "shared").model.state_dict(), t.model.state_dict()
    assert got["enc.cond_aux.4.weight"].dim() == 3 and src["enc.cond_aux.4.weight"].dim() == 2
    assert all(torch.equal(got[k], v) for k, v in src.items() if not k.startswith("enc.cond_aux."))
    t.fit()
    acts_on_a_sample(Policy.load(tmp_path / "split"), data)
