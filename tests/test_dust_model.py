"""dust_model: shapes and masks, per-stream timesteps, the losses' masks, the samplers, and that it learns."""
from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file, save_file

from dust_model import MODELS, build, flow, parameter_count, preset

TINY = preset("tiny")
DUAL = ("dust", "dit_decoupled", "mmdit_joint")


def make_batch(cfg=TINY, b: int = 3, n_cond: int = 5, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    batch = {
        "cond": torch.randn(b, n_cond, cfg.cond_dim, generator=g),
        "cond_mask": torch.ones(b, n_cond, dtype=torch.bool),
        "state": torch.randn(b, cfg.state_dim, generator=g),
        "state_mask": torch.ones(b, cfg.state_dim, dtype=torch.bool),
        "action": torch.randn(b, cfg.chunk, cfg.action_dim, generator=g),
        "action_mask": torch.ones(b, cfg.chunk, cfg.action_dim, dtype=torch.bool),
        "future": torch.randn(b, cfg.vision_tokens, cfg.vision_dim, generator=g),
        "future_mask": torch.ones(b, dtype=torch.bool),
        "embodiment": torch.arange(b) % 2 + 1,
    }
    batch["cond_mask"][0, 3:] = False
    return batch


def seeded(name: str, cfg=TINY, seed: int = 0):
    torch.manual_seed(seed)
    return build(name, cfg)


def randomize_modulation(model) -> None:
    """AdaLN-Zero starts at zero (identity blocks); give it weights so that modulations are visible."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            if ".mod." in name:
                p.normal_(0, 0.2)


@pytest.mark.parametrize("name", MODELS)
def test_shapes_and_finite(name):
    model, batch = seeded(name), make_batch()
    total, parts = model.loss(batch)
    assert total.shape == () and torch.isfinite(total)
    assert "action" in parts and ("wm" in parts) == (name in DUAL) and ("align" in parts) == (name == "flare")
    total.backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
    out = model.sample(make_batch(b=2), steps=3)
    assert out["action"].shape == (2, TINY.chunk, TINY.action_dim) and out["nfe"] == 3
    if name in DUAL:
        assert out["future"].shape == (2, TINY.vision_tokens, TINY.vision_dim)


@pytest.mark.parametrize("name", MODELS)
def test_condition_self_attention_at_its_own_width(name):
    cfg = preset("tiny", cond_layers=1, cond_width=16)
    model, batch = seeded(name, cfg), make_batch(cfg)
    randomize_modulation(model)   # AdaLN-Zero gates the cross-attention off at init
    assert model.enc.cond.proj.weight.shape == (16, cfg.cond_dim)
    total, _ = model.loss(batch)
    total.backward()
    assert model.enc.cond.layers[0].self_attn.in_proj_weight.grad.abs().sum() > 0   # the fused tokens reach the loss
    out = model.sample(make_batch(cfg, b=2), steps=2)
    assert out["action"].shape == (2, cfg.chunk, cfg.action_dim) and torch.isfinite(out["action"]).all()


def test_presets_build_and_count():
    counts = {name: parameter_count(build(name, TINY)) for name in MODELS}
    assert counts["dust"] == counts["mmdit_joint"] > counts["dit_decoupled"]   # two streams: two sets of weights
    assert counts["flare"] > counts["groot_dit"]                                # + the alignment projector
    small = preset("small")
    assert small.width == 128 and preset("paper").width == 1536 and preset("paper").heads == 32
    assert preset("paper").head_dim == 48 and preset("paper").mmdit_layers == 12 and preset("paper").dit_layers == 4
    with pytest.raises(ValueError, match="unknown preset"):
        preset("huge")
    with pytest.raises(ValueError, match="square grid"):
        preset("tiny", vision_tokens=6)
    with pytest.raises(ValueError, match="unknown model"):
        build("dust2", TINY)


def test_each_stream_adaln_takes_its_own_timestep():
    model = seeded("dust")
    randomize_modulation(model)
    seen = {}
    hooks = [m.register_forward_hook(lambda mod, i, o, key=(b, s): seen.__setitem__(key, o.detach().clone()))
             for b, block in enumerate(model.mmdit) for s, m in enumerate(block.mod)]
    batch = make_batch()
    a, o = batch["action"], batch["future"]
    tau_a = torch.full((3,), 0.3)
    model.velocity(batch, a, tau_a, o, torch.full((3,), 0.2))
    first = dict(seen)
    model.velocity(batch, a, tau_a, o, torch.full((3,), 0.9))
    for h in hooks:
        h.remove()
    for b in range(len(model.mmdit)):
        assert torch.equal(first[(b, 0)], seen[(b, 0)]), "the action stream's AdaLN moved with tau_o"
        assert not torch.allclose(first[(b, 1)], seen[(b, 1)]), "the vision stream's AdaLN ignored tau_o"


def test_decoupled_taus_are_independent_and_joint_shares_one():
    taus = {}
    for name in ("dust", "mmdit_joint"):
        model = seeded(name)
        orig = model.velocity

        def spy(batch, a, tau_a, o, tau_o, orig=orig, name=name):
            taus[name] = (tau_a.clone(), tau_o.clone())
            return orig(batch, a, tau_a, o, tau_o)

        model.velocity = spy
        model.loss(make_batch(b=16), generator=torch.Generator().manual_seed(3))
    tau_a, tau_o = taus["dust"]
    assert not torch.allclose(tau_a, tau_o)
    assert torch.equal(*taus["mmdit_joint"])


def test_tau_distribution():
    tau = flow.sample_tau(200_000, generator=torch.Generator().manual_seed(0))
    assert (0.999 - 1) / 0.999 <= float(tau.min()) and float(tau.max()) <= 1.0   # GR00T's range, a hair below 0
    # u ~ Beta(1.5, 1): E[u] = 0.6, so E[tau] = (0.999 - 0.6) / 0.999
    assert float(tau.mean()) == pytest.approx((0.999 - 0.6) / 0.999, abs=3e-3)
    for x in (0.1, 0.5, 0.9):   # P(tau < x) = P(u > s (1 - x)) = 1 - (s (1 - x))^1.5
        assert float((tau < x).float().mean()) == pytest.approx(1 - (0.999 * (1 - x)) ** 1.5, abs=4e-3)


def capture_action_velocity(model):
    out = {}

    def hook(mod, args, v):
        v.retain_grad()
        out["v"] = v
    return out, model.enc.action_out.register_forward_hook(hook)


@pytest.mark.parametrize("name", MODELS)
def test_padded_dims_and_steps_get_no_gradient(name):
    model, batch = seeded(name), make_batch()
    batch["action_mask"][:, :, 2:] = False        # a 2-D embodiment padded to 3 dims
    batch["action_mask"][1, 2:] = False           # chunk padding at an episode end
    cap, hook = capture_action_velocity(model)
    total, _ = model.loss(batch)
    total.backward()
    hook.remove()
    grad = cap["v"].grad
    assert torch.all(grad[~batch["action_mask"]] == 0)
    assert torch.all(grad[batch["action_mask"]] != 0)
    # embodiment slots not in the batch learn nothing
    assert torch.all(model.enc.action_out.fc2.weight.grad[5] == 0)


def test_video_only_and_future_less_samples():
    model = seeded("dust")
    batch = make_batch()
    batch["action_mask"][0] = False      # sample 0: action-free video
    batch["future_mask"][2] = False      # sample 2: no future embedding
    taus = {}
    orig = model.velocity

    def spy(b, a, tau_a, o, tau_o):
        taus["a"], taus["o"] = tau_a, tau_o
        return orig(b, a, tau_a, o, tau_o)

    model.velocity = spy
    g = lambda: torch.Generator().manual_seed(7)  # noqa: E731
    total, parts = model.loss(batch, generator=g())
    assert taus["a"][0] == 0 and taus["o"][2] == 0 and taus["a"][1] > 0 and taus["o"][0] > 0
    # at tau = 0 the tokens are pure noise: the sample's own data does not reach the model
    changed = {k: v.clone() for k, v in batch.items()}
    changed["action"][0] += 100.0
    changed["future"][2] += 100.0
    total2, parts2 = model.loss(changed, generator=g())
    assert float(total2.detach()) == pytest.approx(float(total.detach()), rel=1e-6)
    assert float(parts2["action"]) == pytest.approx(float(parts["action"]), rel=1e-6)


def test_free_cond_grad_off_keeps_action_free_rows_out_of_the_condition_path():
    """arch.free_cond_grad = false: the world-model loss of rows without actions trains the streams, not the
    condition encoder; the rows with actions train it as before, and the forward pass is the same."""
    from dataclasses import replace

    def cond_grad(flag: bool, rows: slice) -> tuple[float, float, torch.Tensor]:
        cfg = replace(TINY, free_cond_grad=flag)
        model = seeded("dust", cfg)
        randomize_modulation(model)       # AdaLN-Zero passes no gradient to the condition at init
        batch = make_batch(cfg)
        batch["action_mask"][1:] = False  # samples 1 and 2: action-free video
        tau = torch.full((3,), 0.5)
        _, v_o = model.velocity(batch, batch["action"], tau, batch["future"], tau)
        v_o[rows].pow(2).mean().backward()
        grads = [p.grad for n, p in model.named_parameters() if n.startswith("enc.cond.") and p.grad is not None]
        vision = [p.grad for n, p in model.named_parameters() if n.startswith("vision_dit") and p.grad is not None]
        return sum(float(g.abs().sum()) for g in grads), sum(float(g.abs().sum()) for g in vision), v_o.detach()

    on_free, on_free_vision, out_on = cond_grad(True, slice(1, None))
    off_free, off_free_vision, out_off = cond_grad(False, slice(1, None))
    assert on_free > 0 and off_free == 0
    assert off_free_vision == pytest.approx(on_free_vision) and off_free_vision > 0
    assert torch.equal(out_on, out_off)
    acting_off, acting_on = cond_grad(False, slice(0, 1))[0], cond_grad(True, slice(0, 1))[0]
    assert acting_off == pytest.approx(acting_on) and acting_on > 0


def test_fixed_seed_gives_identical_losses():
    losses = []
    for _ in range(2):
        model = seeded("dust", seed=11)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
        g = torch.Generator().manual_seed(5)
        run = []
        for step in range(3):
            total, _ = model.loss(make_batch(seed=step), generator=g)
            opt.zero_grad()
            total.backward()
            opt.step()
            run.append(total.item())
        losses.append(run)
    assert losses[0] == losses[1]


@pytest.mark.parametrize("name", MODELS)
def test_state_dict_round_trips_through_safetensors(name, tmp_path):
    model = seeded(name)
    randomize_modulation(model)
    save_file(model.state_dict(), tmp_path / "m.safetensors")
    other = seeded(name, seed=99)
    other.load_state_dict(load_file(tmp_path / "m.safetensors"))
    batch = make_batch()
    g = lambda: torch.Generator().manual_seed(1)  # noqa: E731
    assert torch.equal(model.sample(batch, generator=g())["action"], other.sample(batch, generator=g())["action"])


class Counter:
    """Wraps a model's velocity: counts calls and records each modality's level at each call."""

    def __init__(self, model):
        self.model, self.calls = model, []
        self.orig = model.velocity
        model.velocity = self

    def __call__(self, batch, a, tau_a, o, tau_o):
        self.calls.append((float(tau_a[0]), float(tau_o[0]), a.clone()))
        return self.orig(batch, a, tau_a, o, tau_o)


@pytest.mark.parametrize("n_a,q", [(4, 1), (4, 4), (2, 8), (3, 2)])
def test_async_sampler_counts(n_a, q):
    model = seeded("dust")
    counter = Counter(model)
    out = model.sample(make_batch(), steps=n_a, q=q)
    n_o = n_a * q
    assert out["nfe"] == len(counter.calls) == n_o and out["action_updates"] == n_a
    assert [c[1] for c in counter.calls] == pytest.approx([j / n_o for j in range(n_o)])
    # the actions move only after evaluations at multiples of q, by one level of 1/N_A each
    moved = [not torch.equal(counter.calls[j][2], counter.calls[j + 1][2]) for j in range(n_o - 1)]
    assert moved == [j % q == 0 for j in range(n_o - 1)]
    assert [c[0] for c in counter.calls] == pytest.approx([((j + q - 1) // q) / n_a for j in range(n_o)])


def test_sampling_modes():
    model = seeded("dust")
    randomize_modulation(model)
    batch = make_batch()
    g = lambda: torch.Generator().manual_seed(2)  # noqa: E731
    counter = Counter(model)
    inv = model.sample(batch, steps=4, mode="inverse", generator=g())
    assert torch.equal(inv["future"], batch["future"]) and inv["nfe"] == 4
    assert all(c[1] == 1.0 for c in counter.calls)
    counter.calls.clear()
    fwd = model.sample(batch, steps=2, q=3, mode="forward", generator=g())
    assert torch.equal(fwd["action"], batch["action"]) and fwd["nfe"] == 6 and fwd["action_updates"] == 0
    assert all(c[0] == 1.0 for c in counter.calls)
    counter.calls.clear()
    zero = model.sample(batch, steps=4, mode="zero_vision", generator=g())
    gen = g()
    noise_a = torch.randn((3, TINY.chunk, TINY.action_dim), generator=gen)
    noise_o = torch.randn((3, TINY.vision_tokens, TINY.vision_dim), generator=gen)
    assert zero["nfe"] == 4 and all(c[1] == 0.0 for c in counter.calls)
    assert torch.equal(zero["future"], noise_o) and not torch.equal(zero["action"], noise_a)
    with pytest.raises(ValueError, match="unknown sampling mode"):
        model.sample(batch, mode="backward")
    with pytest.raises(ValueError, match="q = 1"):
        build("mmdit_joint", TINY).sample(batch, q=4)
    with pytest.raises(ValueError, match="actions only"):
        build("groot_dit", TINY).sample(batch, mode="inverse")
    with pytest.raises(ValueError, match="embodiment ids"):
        model.sample(dict(batch, embodiment=torch.tensor([1, 9, 1])))


def train(model, make, steps: int, lr: float = 3e-3, seed: int = 0, cosine: bool = False):
    opt = torch.optim.AdamW(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps) if cosine else None
    g = torch.Generator().manual_seed(seed)
    for step in range(steps):
        total, _ = model.loss(make(g), generator=g)
        opt.zero_grad()
        total.backward()
        opt.step()
        if sched is not None:
            sched.step()
    return model.eval()


def test_flow_matching_reproduces_a_2d_mixture():
    """Actions-only flow matching on a k=1, 2-D mixture: the samples' cluster weights and means."""
    cfg = preset("tiny", chunk=1, action_dim=2, width=64, hidden=64)
    means, weights = torch.tensor([[-1.5, 0.5], [1.0, -1.0], [1.0, 1.5]]), torch.tensor([0.5, 0.3, 0.2])

    def make(g, b=128):
        batch = make_batch(cfg, b=b)
        batch["cond"] = torch.ones_like(batch["cond"])
        batch["state"] = torch.zeros_like(batch["state"])
        batch["embodiment"] = torch.ones(b, dtype=torch.long)
        comp = torch.multinomial(weights, b, replacement=True, generator=g)
        batch["action"] = (means[comp] + 0.15 * torch.randn(b, 2, generator=g))[:, None]
        return batch

    # 800 steps with a cosine decay: weight errors <= 0.035 and mean errors <= 0.07 over 3 seeds and 1 or 2
    # threads when I checked; 450 constant-lr steps left 0.08 on another CPU (the run is sensitive to kernels)
    model = train(seeded("groot_dit", cfg), make, steps=800, cosine=True)
    out = model.sample(make(torch.Generator().manual_seed(9), b=1500), steps=16,
                       generator=torch.Generator().manual_seed(4))["action"][:, 0]
    nearest = torch.cdist(out, means).argmin(1)
    got = torch.bincount(nearest, minlength=3).float() / len(out)
    assert torch.allclose(got, weights, atol=0.08), got
    for c in range(3):
        assert torch.allclose(out[nearest == c].mean(0), means[c], atol=0.25)


def test_actions_follow_the_future_and_degrade_with_its_noise():
    """Paper appendix table: with a clean future (inverse dynamics) actions are accurate; noise on it hurts."""
    cfg = preset("tiny", width=64, hidden=64)

    def make(g, b=128):
        batch = make_batch(cfg, b=b)
        batch["cond"] = torch.ones_like(batch["cond"])
        batch["embodiment"] = torch.ones(b, dtype=torch.long)
        batch["future"] = torch.randn(b, cfg.vision_tokens, cfg.vision_dim, generator=g)
        # every action step is the (scaled) mean of the future tokens' leading dims: a function of the future only
        mean = 2 * batch["future"][:, :, :cfg.action_dim].mean(1, keepdim=True)
        batch["action"] = mean.expand(b, cfg.chunk, cfg.action_dim).contiguous()
        return batch

    model = train(seeded("dust", cfg), make, steps=400)
    test = make(torch.Generator().manual_seed(77), b=512)
    mse = []
    for level in (0.0, 0.5, 1.0):
        g = torch.Generator().manual_seed(5)
        noisy = dict(test, future=(1 - level) * test["future"] + level * torch.randn(test["future"].shape, generator=g))
        pred = model.sample(noisy, steps=4, mode="inverse", generator=g)["action"]
        mse.append(float(((pred - test["action"]) ** 2).mean()))
    variance = float(test["action"].var())
    assert mse[0] < 0.5 * variance, (mse, variance)
    assert mse[0] < mse[1] < mse[2], mse


def test_category_linear_matches_the_per_sample_gather_with_mixed_embodiments():
    """The grouped forward (one matmul per embodiment present) gives GR00T's per-sample gather's values and
    gradients, for 2-D and 3-D inputs, with one embodiment or several in the batch."""
    from dust_model.blocks import CategorySpecificLinear

    torch.manual_seed(0)
    layer = CategorySpecificLinear(5, 7, 3)
    with torch.no_grad():
        layer.bias.normal_()
    for shape, cat in (((6, 4, 7), torch.tensor([3, 0, 3, 4, 0, 3])), ((6, 7), torch.tensor([1, 1, 1, 1, 1, 1])),
                       ((6, 7), torch.tensor([4, 2, 0, 2, 4, 1]))):
        x = torch.randn(*shape, requires_grad=True)
        got = layer(x, cat)
        xs = x[:, None] if x.dim() == 2 else x
        want = torch.bmm(xs, layer.weight[cat]) + layer.bias[cat][:, None]
        want = want[:, 0] if x.dim() == 2 else want
        assert got.shape == want.shape
        torch.testing.assert_close(got, want)
        g = torch.randn_like(got)
        gx, gw, gb = torch.autograd.grad(got, (x, layer.weight, layer.bias), g)
        wx, ww, wb = torch.autograd.grad(want, (x, layer.weight, layer.bias), g)
        torch.testing.assert_close(gx, wx), torch.testing.assert_close(gw, ww), torch.testing.assert_close(gb, wb)
        absent = [c for c in range(5) if c not in cat.tolist()]
        assert float(gw[absent].abs().sum()) == 0.0   # an embodiment not in the batch gets no gradient
