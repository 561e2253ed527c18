"""Tests of the sampler's maths: eq. 13's terms, Tweedie, value gradients, SR, schedules."""

import math
from types import SimpleNamespace

import pytest
import torch
from diffusers import DDPMScheduler
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_ragdiff.configuration_ragdiff import GuidanceConfig, RagDiffConfig
from lerobot_ragdiff.constraints import (
    SCHEDULES,
    afford_cost,
    force_cost,
    goal_cost,
    schedule_weight,
    sdf_box,
    sdf_capsule,
    sdf_halfspace,
    sdf_intersection,
    sdf_sphere,
    sdf_union,
)
from lerobot_ragdiff.heads import ContactForceModel
from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy
from lerobot_ragdiff.preferences import Preference, Region
from lerobot_ragdiff.sampling import ChunkGuidance, ReverseDiffusion, clip_per_sample, tweedie_x0
from test_policy import make_batch, make_config


def tiny_model(**guidance):
    config = make_config(guidance=GuidanceConfig(**guidance))
    return RagDiffPolicy(config).eval().model


def run(model, context, guidance, mode, seed=0):
    torch.manual_seed(seed)
    noise = torch.randn(context.shape[0], model.config.horizon, 3)
    torch.manual_seed(seed + 1)
    return ReverseDiffusion(model).sample(context, guidance, mode, noise=noise)


def some_guidance(model, context):
    prompt = torch.randn(context.shape[0], 4, model.config.d_model)
    cost = lambda x0, repeats=1: (x0 - 0.5).pow(2).sum((1, 2))  # noqa: E731
    return ChunkGuidance(prompt=prompt, cost_fn=cost, guard_fn=lambda c: c)


def test_zero_scales_reproduce_dp_exactly():
    model = tiny_model(attn_scale=0.0, value_scale=0.0)
    context = model.context_tokens(make_batch(model.config))
    dp = run(model, context, None, "dp")
    for mode in ("iatten", "value", "ragdiff"):
        torch.testing.assert_close(run(model, context, some_guidance(model, context), mode), dp, rtol=0, atol=0)


def test_attn_scale_one_equals_sampling_with_prompt_in_context():
    model = tiny_model(attn_scale=1.0, attn_schedule="constant")
    context = model.context_tokens(make_batch(model.config))
    guidance = some_guidance(model, context)
    guided = run(model, context, ChunkGuidance(prompt=guidance.prompt), "iatten")
    plain = run(model, torch.cat([context, guidance.prompt], dim=1), None, "dp")
    torch.testing.assert_close(guided, plain, rtol=1e-4, atol=1e-5)


def test_ood_gated_samples_get_no_prompt_guidance():
    model = tiny_model(attn_scale=2.0, attn_schedule="constant")
    context = model.context_tokens(make_batch(model.config))
    guidance = some_guidance(model, context)
    gated = ChunkGuidance(prompt=guidance.prompt, prompt_valid=torch.tensor([False, True, False]))
    out = run(model, context, gated, "iatten")
    dp = run(model, context, None, "dp")
    torch.testing.assert_close(out[[0, 2]], dp[[0, 2]], rtol=1e-4, atol=1e-5)
    assert (out[1] - dp[1]).abs().max() > 1e-3


def test_tweedie_recovers_x0_given_the_true_noise():
    scheduler = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2")
    x0, eps = torch.randn(4, 8, 2, dtype=torch.float64), torch.randn(4, 8, 2, dtype=torch.float64)
    for t in (0, 10, 50, 99):
        xt = scheduler.add_noise(x0, eps, torch.full((4,), t))
        alpha_bar = scheduler.alphas_cumprod[t].double()
        torch.testing.assert_close(tweedie_x0(xt, eps, alpha_bar), x0, rtol=1e-9, atol=1e-9)


# --- value functions --------------------------------------------------------------------------------

def _gradcheck(fn, x):
    x = x.double().requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (x,), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("region", [
    Region("circle", center=(0.0, 0.0), radius=1.0),
    Region("box", center=(0.2, -0.1), half_extents=(0.7, 0.4), angle=0.5),
    Region("capsule", start=(0.0, 0.0, 0.0), end=(1.0, 0.5, 0.0), radius=0.3),
    Region("sphere", center=(0.1, 0.2, 0.3), radius=0.5),
    Region("halfspace", normal=(1.0, 1.0), offset=0.2),
])
def test_afford_gradient_matches_finite_differences_and_vanishes_outside(region):
    torch.manual_seed(0)
    x = 0.6 * torch.randn(2, 5, region.dim)
    _gradcheck(lambda p: afford_cost(p, (region,), margin=0.2).sum(), x)
    far = torch.full((1, 3, region.dim), 50.0) * (-1 if region.kind == "halfspace" else 1)
    far = far.requires_grad_(True)
    cost = afford_cost(far, (region,), margin=0.2)
    (grad,) = torch.autograd.grad(cost.sum(), far)
    assert cost.item() == 0 and grad.abs().max() == 0


def test_force_and_goal_gradients_match_finite_differences():
    torch.manual_seed(0)
    _gradcheck(lambda f: force_cost(f, 1.0).sum(), torch.rand(3, 6) * 2)
    _gradcheck(lambda p: goal_cost(p, (0.3, -0.2)).sum(), torch.randn(3, 6, 2))
    below = torch.full((2, 4), 0.5, requires_grad=True)
    (grad,) = torch.autograd.grad(force_cost(below, 1.0).sum(), below)
    assert grad.abs().max() == 0
    at_goal = torch.tensor([[[0.3, -0.2]] * 4], requires_grad=True)
    (grad,) = torch.autograd.grad(goal_cost(at_goal, (0.3, -0.2)).sum(), at_goal)
    assert grad.abs().max() == 0


def test_force_floor_holds_predicted_contact_up_and_leaves_the_rest_alone():
    """The contact floor costs a predicted force between half the floor and the floor (its gradient
    asks for more force there), nothing out of contact or inside the band, and the limit's cost as
    before; a floor at or over the limit is ignored."""
    forces = torch.tensor([[0.5, 2.0, 3.0, 5.0, 9.0, 12.0]], requires_grad=True)  # floor 4, limit 10
    cost = force_cost(forces, 10.0, floor=4.0)
    (grad,) = torch.autograd.grad(cost.sum(), forces)
    assert cost.item() == pytest.approx((4 - 2) ** 2 + (4 - 3) ** 2 + (12 - 10) ** 2)
    assert grad[0, 0] == 0 and grad[0, 1] < 0 and grad[0, 2] < 0  # out of contact; short of the floor
    assert grad[0, 3] == 0 and grad[0, 4] == 0 and grad[0, 5] > 0  # inside the band; over the limit
    _gradcheck(lambda f: force_cost(f, 10.0, floor=4.0).sum(), torch.tensor([[2.5, 3.5, 11.0]]))
    torch.testing.assert_close(force_cost(forces, 3.0, floor=4.0), force_cost(forces, 3.0))


def test_sdf_values_on_crafted_points():
    p = torch.tensor([[0.0, 0.0], [2.0, 0.0], [0.5, 0.0]])
    torch.testing.assert_close(sdf_sphere(p, (0.0, 0.0), 1.0), torch.tensor([-1.0, 1.0, -0.5]))
    torch.testing.assert_close(sdf_box(p, (0.0, 0.0), (1.0, 0.5)), torch.tensor([-0.5, 1.0, -0.5]), atol=1e-5, rtol=0)
    # A box rotated by 90 degrees swaps its extents.
    torch.testing.assert_close(sdf_box(torch.tensor([[0.0, 0.9]]), (0.0, 0.0), (1.0, 0.5), math.pi / 2),
                               torch.tensor([-0.1]), atol=1e-5, rtol=0)
    torch.testing.assert_close(sdf_capsule(torch.tensor([[0.5, 1.0]]), (0.0, 0.0), (1.0, 0.0), 0.25),
                               torch.tensor([0.75]))
    torch.testing.assert_close(sdf_halfspace(torch.tensor([[2.0, 0.0]]), (1.0, 0.0), 1.0), torch.tensor([-1.0]))
    a, b = torch.tensor([1.0, -2.0]), torch.tensor([0.5, 3.0])
    assert sdf_union(a, b).tolist() == [0.5, -2.0] and sdf_intersection(a, b).tolist() == [1.0, 3.0]


def test_schedules():
    for name in SCHEDULES:
        for u in (0.0, 0.3, 1.0):
            assert 0.0 <= schedule_weight(name, u, (0.2, 0.6)) <= 1.0
    assert schedule_weight("cosine_early", 0.0) == 1.0 and schedule_weight("cosine_early", 1.0) < 1e-12
    assert schedule_weight("linear_late", 0.25) == 0.25
    assert schedule_weight("window", 0.1, (0.2, 0.6)) == 0 and schedule_weight("window", 0.4, (0.2, 0.6)) == 1
    with pytest.raises(ValueError, match="Unknown schedule"):
        schedule_weight("sawtooth", 0.5)


# --- a synthetic multimodal 2-D "policy" with an exact denoiser ----------------------------------------

class MixtureDenoiser(torch.nn.Module):
    """The exact ε-predictor of data that is a 50/50 mixture of two constant chunks (+ small noise)."""

    def __init__(self, modes: torch.Tensor, sigma: float, scheduler):
        super().__init__()
        self.modes, self.sigma, self.alphas = modes, sigma, scheduler.alphas_cumprod

    def memory_kv(self, context, prompt=None):
        return None

    def forward(self, x, t, kv, mask=None):
        ab = self.alphas[t[0]].to(x.dtype)
        var = ab * self.sigma**2 + (1 - ab)
        diff = x[:, None] - ab.sqrt() * self.modes[None]  # (B, M, H, D)
        logp = -(diff**2).sum((2, 3)) / (2 * var)
        resp = torch.softmax(logp, dim=1)[..., None, None]
        score = -(resp * diff).sum(1) / var
        return -(1 - ab).sqrt() * score


def mixture_model(value_scale: float):
    horizon, sched = 8, DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=False)
    modes = torch.stack([torch.tensor([-0.6, 0.0]).expand(horizon, 2), torch.tensor([0.6, 0.0]).expand(horizon, 2)])
    config = SimpleNamespace(horizon=horizon, action_feature=PolicyFeature(FeatureType.ACTION, (2,)),
                             prediction_type="epsilon",
                             guidance=GuidanceConfig(value_scale=value_scale, value_schedule="constant", margin=0.1))
    return SimpleNamespace(config=config, denoiser=MixtureDenoiser(modes, 0.05, sched), noise_scheduler=sched,
                           num_inference_steps=100)


def test_value_guidance_cuts_region_violations_by_80_percent_on_a_multimodal_policy():
    region = Region("circle", center=(-0.6, 0.0), radius=0.3)
    guidance = ChunkGuidance(cost_fn=lambda x0, repeats=1: afford_cost(x0, (region,), margin=0.1))
    context = torch.zeros(400, 1, 1)
    rates = {}
    for name, scale in (("dp", 0.0), ("value", 0.5)):
        torch.manual_seed(0)
        chunks = ReverseDiffusion(mixture_model(scale)).sample(context, guidance, "value" if scale else "dp")
        from lerobot_ragdiff.constraints import avoid_sdf

        rates[name] = (avoid_sdf((region,), chunks) < 0).float().mean().item()
    assert 0.3 < rates["dp"] < 0.7  # the base really is multimodal
    assert rates["value"] <= 0.2 * rates["dp"], rates


def test_sample_and_rank_returns_the_argmin():
    model = tiny_model(sr_samples=5)
    context = model.context_tokens(make_batch(model.config, b=2))
    target = torch.tensor([0.3, -0.2, 0.1])
    cost = lambda x0, repeats=1: (x0 - target).pow(2).sum((1, 2))  # noqa: E731
    sampler = ReverseDiffusion(model)
    torch.manual_seed(3)
    best = sampler.sample(context, ChunkGuidance(cost_fn=cost), "sr")
    torch.manual_seed(3)
    all_chunks = sampler._loop(context.repeat_interleave(5, 0), ChunkGuidance(), frozenset(), None, None, 5)
    costs = cost(all_chunks).view(2, 5)
    expected = all_chunks.view(2, 5, *all_chunks.shape[1:])[torch.arange(2), costs.argmin(1)]
    torch.testing.assert_close(best, expected, rtol=0, atol=0)


def test_extreme_scales_never_produce_nan():
    model = tiny_model(attn_scale=1e6, value_scale=1e9, attn_schedule="constant", value_schedule="constant")
    context = model.context_tokens(make_batch(model.config))
    guidance = some_guidance(model, context)
    guidance.cost_fn = lambda x0, repeats=1: (x0 * 1e12).pow(2).sum((1, 2))
    out = run(model, context, guidance, "ragdiff")
    assert torch.isfinite(out).all()


FORCE_INPUTS = {"observation.state": PolicyFeature(FeatureType.STATE, (2,)),
                "observation.environment_state": PolicyFeature(FeatureType.ENV, (6,)),
                "observation.force": PolicyFeature(FeatureType.STATE, (1,))}


def force_stats(action_lo=0.0, action_hi=5.0):
    stats = {k: {"min": torch.zeros(f.shape), "max": torch.ones(f.shape) * 5, "mean": torch.zeros(f.shape),
                 "std": torch.ones(f.shape)} for k, f in FORCE_INPUTS.items()}
    stats["action"] = {"min": torch.full((3,), action_lo), "max": torch.full((3,), action_hi),
                       "mean": torch.zeros(3), "std": torch.ones(3)}
    return stats


@pytest.mark.parametrize("force_model", ["transition", "contact"])
def test_auxiliary_losses_leave_the_denoisers_gradients_untouched(force_model):
    inputs, stats = FORCE_INPUTS, force_stats()
    config = make_config(input_features=inputs, force_model=force_model,
                         force_position_dims=[0, 1] if force_model == "contact" else None, guidance=GuidanceConfig(
        train_constraint={"regions": [{"kind": "circle", "center": [1, 1], "radius": 1}], "force_threshold": 2}))
    policy = RagDiffPolicy(config, dataset_stats=stats)
    assert policy.forces.force_head is not None and policy.cg_classifier is not None
    batch = make_batch(config)
    batch["observation.force"] = torch.rand(3, 2, 1)
    batch["action"] = torch.randn(3, config.horizon, 3)
    batch["action_is_pad"] = torch.zeros(3, config.horizon, dtype=torch.bool)

    def grads(total: bool):
        policy.zero_grad()
        torch.manual_seed(0)
        loss, info = policy.forward(batch)
        if not total:
            torch.manual_seed(0)
            loss = policy.model.compute_loss(policy.stack_images(batch))
        loss.backward()
        return {n: p.grad.clone() for n, p in policy.model.named_parameters()}, info

    with_aux, info = grads(True)
    alone, _ = grads(False)
    assert {"force_loss", "cg_loss"} <= set(info)
    for name, grad in alone.items():
        torch.testing.assert_close(with_aux[name], grad, rtol=0, atol=0, msg=name)
    # ...and every parameter, heads included, is trained (DDP).
    policy.zero_grad()
    policy.forward(batch)[0].backward()
    assert [n for n, p in policy.named_parameters() if p.grad is None] == []


def first_position_head() -> torch.nn.Linear:
    """A g_phi net (2 position + 6 env features) whose force is its first position feature."""
    head = torch.nn.Linear(2 + 6, 1)
    with torch.no_grad():
        head.weight.zero_()
        head.weight[0, 0] = 1.0
        head.bias.zero_()
    return head


def test_contact_force_model_is_read_at_the_commanded_positions():
    # Actions and states are normalised with different ranges; g_phi here reads the first position
    # coordinate in the state's normalisation, so its force in physical units is the commanded
    # coordinate itself (both in [0, 5]), whatever the tool's current position.
    config = make_config(input_features=FORCE_INPUTS, force_model="contact", force_position_dims=[1, 0])
    policy = RagDiffPolicy(config, dataset_stats=force_stats(action_lo=-2.0, action_hi=8.0))
    assert isinstance(policy.forces.force_head, ContactForceModel)
    head = first_position_head()  # position feature 0 = state dim 1, commanded by action dim 0
    policy.forces.force_head.net = head
    commanded = torch.tensor([[[0.5, 4.0, 1.0], [3.0, 0.0, 2.0]]])  # physical, (1, T=2, 3)
    x = policy.stats.normalize(commanded, "action")
    for current in (torch.tensor([-1.0, 1.0]), torch.tensor([0.3, -0.7])):  # normalised state
        state = torch.cat([current, torch.zeros(6)]).view(1, 1, 8)
        torch.testing.assert_close(policy.forces.chunk_force(state)(x), torch.tensor([[0.5, 3.0]]))
    # The gradient reaches the commanded coordinate (what value guidance needs) and nothing else.
    x = x.clone().requires_grad_(True)
    policy.forces.chunk_force(torch.zeros(1, 1, 8))(x).sum().backward()
    assert x.grad[..., 0].abs().min() > 0 and x.grad[..., 1:].abs().max() == 0
    # With `guidance.position_dims` the commanded coordinates are those action dimensions.
    config = make_config(input_features=FORCE_INPUTS, force_model="contact", force_position_dims=[1, 0],
                         guidance=GuidanceConfig(position_dims=(2, 1)))
    moved = RagDiffPolicy(config, dataset_stats=force_stats(action_lo=-2.0, action_hi=8.0))
    moved.forces.force_head.net = head
    x = moved.stats.normalize(commanded, "action")
    torch.testing.assert_close(moved.forces.chunk_force(torch.zeros(1, 1, 8))(x), torch.tensor([[1.0, 2.0]]))


def test_value_cost_applies_the_configured_force_floor():
    # g_phi as above: the predicted force is the commanded first coordinate, in physical units.
    head = first_position_head()
    commanded = torch.tensor([[[0.5, 4.0, 1.0], [3.0, 0.0, 2.0]]])
    costs = {}
    for floor in (None, 4.0):
        config = make_config(input_features=FORCE_INPUTS, force_model="contact", force_position_dims=[1, 0],
                             guidance=GuidanceConfig(force_floor=floor))
        policy = RagDiffPolicy(config, dataset_stats=force_stats(action_lo=-2.0, action_hi=8.0))
        policy.forces.force_head.net = head
        x = policy.stats.normalize(commanded, "action")
        n_past = config.n_obs_steps - 1
        forces = commanded[0, n_past:, 0]
        cost = policy.guidance.costs.cost_fn([Preference(force_threshold=4.5)], torch.zeros(1, 8))(x)
        costs[floor] = cost.item()
        expected = force_cost(forces[None], 4.5, floor).item()
        assert cost.item() == pytest.approx(expected)
    # The step commanded to 3 N lies in contact (>= 2 N) and under the 4 N floor: it costs only with it.
    assert costs[None] == 0 and costs[4.0] == pytest.approx(1.0)


def test_aux_lr_puts_the_heads_in_their_own_param_group():
    config = make_config(input_features=FORCE_INPUTS, force_model="contact", force_position_dims=[0, 1],
                         aux_lr=1e-3, guidance=GuidanceConfig(train_constraint={"force_threshold": 2}))
    policy = RagDiffPolicy(config, dataset_stats=force_stats())
    base, heads = config.get_optimizer_preset().build(policy.get_optim_params()).param_groups
    assert (base["lr"], heads["lr"]) == (config.optimizer_lr, 1e-3)
    head_params = {id(p) for m in (policy.forces.force_head, policy.cg_classifier) for p in m.parameters()}
    assert {id(p) for p in heads["params"]} == head_params
    assert len(base["params"]) + len(heads["params"]) == len(list(policy.parameters()))
    # None keeps one group at the policy's lr, as before.
    config = make_config(input_features=FORCE_INPUTS)
    groups = config.get_optimizer_preset().build(RagDiffPolicy(config, dataset_stats=force_stats())
                                                  .get_optim_params()).param_groups
    assert len(groups) == 1 and groups[0]["lr"] == config.optimizer_lr
    for bad in (0.0, -1e-3, float("nan"), True):
        with pytest.raises(ValueError, match="aux_lr"):
            RagDiffConfig(device="cpu", aux_lr=bad)


def test_value_term_weights_clip_each_term_on_its_own():
    # A steep term and a gentle one: under one clip the steep one sets the direction; with per-term
    # clipping the weights set the two step lengths.
    model = tiny_model(value_term_weights={"force": 1 / 3})
    x0 = torch.randn(2, model.config.horizon, 3)
    steep = lambda x, repeats=1: 1000 * (x - 1).pow(2).sum((1, 2))  # noqa: E731
    gentle = lambda x, repeats=1: (x + 1).pow(2).sum((1, 2))  # noqa: E731
    total = lambda x, repeats=1: steep(x) + gentle(x)  # noqa: E731
    sampler = ReverseDiffusion(model)
    guidance = ChunkGuidance(cost_fn=total, term_cost_fns={"force": steep, "afford": gentle})
    clip = lambda g: clip_per_sample(g, model.config.guidance.grad_clip)  # noqa: E731
    expected = clip(2000 * (x0 - 1)) / 3 + clip(2 * (x0 + 1))
    torch.testing.assert_close(sampler._value_gradient(guidance, x0, 1), expected)
    # Without the weights (or without per-term costs) it is grad J, as before.
    torch.testing.assert_close(sampler._value_gradient(ChunkGuidance(cost_fn=total), x0, 1),
                               2000 * (x0 - 1) + 2 * (x0 + 1))
    # The policy's per-term costs are lambda_i J_i: they add up to J.
    config = make_config(input_features=FORCE_INPUTS, guidance=GuidanceConfig(lambda_afford=30.0, lambda_force=0.5))
    policy = RagDiffPolicy(config, dataset_stats=force_stats())

    class PressingHard(torch.nn.Module):  # normalised 1 + a/10: about 5 N, over the 1 N limit
        def forward(self, state, action):
            return 1.0 + 0.1 * action.sum(-1)

    policy.forces.force_head = PressingHard()
    torch.manual_seed(0)
    pref = Preference.from_dict({"force_threshold": 1.0, "goal": [1.0, 1.0, 1.0],
                                 "regions": [{"kind": "sphere", "center": [2.5, 2.5, 2.5], "radius": 2.0}]})
    state, chunk = torch.zeros(2, 8), torch.rand(2, config.horizon, 3) * 2 - 1
    terms = [policy.guidance.costs.cost_fn([pref, pref], state, only=t)(chunk) for t in ("force", "afford", "goal")]
    assert all((t > 0).all() for t in terms)
    torch.testing.assert_close(sum(terms), policy.guidance.costs.cost_fn([pref, pref], state)(chunk))
    for bad in ({"speed": 1.0}, {"force": -1.0}, {"afford": float("inf")}):
        with pytest.raises(ValueError, match="value_term_weights"):
            GuidanceConfig(value_term_weights=bad).validate()


def test_bad_force_model_config_is_a_clear_error():
    with pytest.raises(ValueError, match="force_model"):
        RagDiffConfig(device="cpu", force_model="spring")
    with pytest.raises(ValueError, match="force_position_dims"):
        RagDiffConfig(device="cpu", force_model="contact")
    for dims in ([], [0, 0], [-1], [True]):
        with pytest.raises(ValueError, match="force_position_dims"):
            RagDiffConfig(device="cpu", force_model="contact", force_position_dims=dims)
    with pytest.raises(ValueError, match="must index `observation.state`"):  # the state has 2 dims
        RagDiffPolicy(make_config(input_features=FORCE_INPUTS, force_model="contact", force_position_dims=[0, 2]),
                      dataset_stats=force_stats())
    with pytest.raises(ValueError, match="guidance.position_dims"):  # 3 action dims for 2 state dims
        RagDiffPolicy(make_config(input_features=FORCE_INPUTS, force_model="contact", force_position_dims=[0, 1],
                                  guidance=GuidanceConfig(position_dims=(0, 1, 2))), dataset_stats=force_stats())


def test_bad_guidance_config_names_the_field():
    for overrides, field in (({"value_scale": -1.0}, "value_scale"), ({"attn_schedule": "zigzag"}, "attn_schedule"),
                             ({"grad_clip": 0.0}, "grad_clip"), ({"value_window": (0.8, 0.2)}, "value_window"),
                             ({"train_constraint": {"force_threshold": -3}}, "train_constraint"),
                             ({"force_floor": -2.0}, "force_floor"), ({"force_floor": float("nan")}, "force_floor")):
        with pytest.raises(ValueError, match=field):
            RagDiffConfig(device="cpu", guidance=GuidanceConfig(**overrides))
    with pytest.raises(ValueError, match="sampler"):
        RagDiffConfig(device="cpu", sampler="magic")


@pytest.mark.parametrize("bad, match", [
    ({"force_threshold": -1}, "force_threshold must be a positive"),
    ({"force_threshold": float("nan")}, "force_threshold must be a positive"),
    ({"regions": [{"kind": "blob", "center": [0, 0]}]}, "Unknown region kind"),
    ({"regions": [{"kind": "circle", "center": [0, float("inf")], "radius": 1}]}, "finite"),
    ({"regions": [{"kind": "box", "center": [0, 0], "half_extents": [1, -1]}]}, "half_extents"),
    ({"goal": [1, 2, 3, 4]}, "goal must have"),
    ({"temperature": 3}, "Unknown preference fields"),
])
def test_bad_preferences_are_clear_errors(bad, match):
    with pytest.raises(ValueError, match=match):
        Preference.from_dict(bad)


@pytest.mark.parametrize("mode", ["dp", "iatten", "value", "ragdiff"])
def test_cached_batched_sampler_matches_the_unoptimised_reference(mode):
    model = tiny_model(attn_scale=1.5, value_scale=0.5, attn_schedule="constant", value_schedule="constant")
    context = model.context_tokens(make_batch(model.config))
    guidance = some_guidance(model, context)
    guidance.prompt_valid = torch.tensor([True, False, True])
    outs = []
    for reference in (False, True):
        torch.manual_seed(0)
        noise = torch.randn(3, model.config.horizon, 3)
        torch.manual_seed(1)
        outs.append(ReverseDiffusion(model, reference=reference).sample(context, guidance, mode, noise=noise))
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_compiled_denoiser_matches_eager():
    eager = tiny_model()
    compiled_cfg = make_config(compile_model=True, compile_mode="default")
    compiled = RagDiffPolicy(compiled_cfg).eval().model
    compiled.load_state_dict(eager.state_dict())
    context = eager.context_tokens(make_batch(eager.config))
    x, t = torch.randn(3, eager.config.horizon, 3), torch.full((3,), 7)
    with torch.no_grad():
        ref = eager.denoiser(x, t, eager.denoiser.memory_kv(context))
        out = compiled.denoiser(x, t, compiled.denoiser.memory_kv(context))
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)
    assert set(compiled.state_dict()) == set(eager.state_dict())  # checkpoints are unchanged


@pytest.mark.parametrize("sampler, replan_on_force, replans", [
    ("value", True, True), ("value", False, False), ("dp", True, False)])
def test_replan_on_force_replans_when_the_measured_force_exceeds_the_guiding_limit(sampler, replan_on_force, replans):
    config = make_config(input_features=FORCE_INPUTS, force_model="contact", force_position_dims=[0, 1], sampler=sampler,
                         guidance=GuidanceConfig(replan_on_force=replan_on_force, preference={"force_threshold": 3.0}))
    policy = RagDiffPolicy(config, dataset_stats=force_stats()).eval()  # force stats: MIN_MAX over [0, 5]
    policy.reset()

    def obs(newtons: float) -> dict:
        return {"observation.state": torch.zeros(1, 2), "observation.environment_state": torch.zeros(1, 6),
                "observation.force": torch.tensor([[newtons / 5 * 2 - 1]])}

    with torch.no_grad():
        policy.select_action(obs(1.0))
        left = len(policy._queues["action"])
        assert left == config.n_action_steps - 1
        policy.select_action(obs(2.9))  # under the limit: the chunk goes on
        assert len(policy._queues["action"]) == left - 1
        policy.select_action(obs(3.5))  # over it: a fresh chunk, one action taken from it
        assert len(policy._queues["action"]) == (config.n_action_steps - 1 if replans else left - 2)


def test_replan_on_force_is_checked():
    with pytest.raises(ValueError, match="replan_on_force"):
        GuidanceConfig(replan_on_force="yes").validate()


class _OffsetForce(torch.nn.Module):
    """h_phi as a stiff arm: 1 N per mm that the first position's command lies below the measured one
    (normalised over [0, 5] N as `force_stats` has it)."""

    def forward(self, state, action, tool):
        # tool[..., 0]: the offset in units of StepForceModel.OFFSET_SCALE (0.01), as h_phi reads it
        newtons = 10.0 * torch.relu(-tool[..., 0])
        return newtons / 5 * 2 - 1


def step_guard_policy(**guidance):
    config = make_config(input_features=FORCE_INPUTS, force_model="contact", force_position_dims=[0, 1],
                         step_force_model=True, sampler="value",
                         guidance=GuidanceConfig(preference={"force_threshold": 3.0}, **guidance))
    policy = RagDiffPolicy(config, dataset_stats=force_stats()).eval()
    policy.forces.step_force_head = _OffsetForce()
    return config, policy


@pytest.mark.parametrize("guarded,fraction", [(True, 1.0), (True, 0.5), (False, 1.0)])
def test_step_guard_projects_each_executed_action_under_the_limit(guarded, fraction):
    _, policy = step_guard_policy(guard_iters=400, guard_max_step=0.01, guard_force_fraction=fraction)
    # the tool measured at the top of its range (5 m): every command lies below it and presses
    obs = {"observation.state": torch.full((1, 2), 1.0), "observation.environment_state": torch.zeros(1, 6),
           "observation.force": torch.full((1, 1), -1.0)}
    with torch.inference_mode():  # as lerobot-eval runs policies
        policy.reset()
        policy.select_action(obs)
        policy.guidance.step_guard_limits = [(0, 3.0)] if guarded else []  # what chunk_guidance sets for a guard mode
        policy._queues["action"][0] = torch.zeros(1, 3)  # the next planned action: 2.5 m, far below the tool
        planned = policy._queues["action"][0].clone()
        action = policy.select_action(obs)
        state = policy.forces.state_features(policy.queued_window())
        force = policy.forces.step_force(state)
    assert float(force(planned)) > 3.0  # the plan presses too hard: the check below is not vacuous
    if guarded:  # to the limit, or to the fraction of it that leaves a margin for h_phi's error
        assert 3.0 * fraction - 0.05 <= float(force(action)) <= 3.0 * fraction + 1e-3
        assert float((action - planned).abs().max()) > 0
    else:
        assert torch.equal(action, planned)


def test_step_guard_needs_a_step_force_model():
    config = make_config(input_features=FORCE_INPUTS, force_model="contact", force_position_dims=[0, 1],
                         sampler="ragdiff_guard", guidance=GuidanceConfig(guard_each_step=True))
    policy = RagDiffPolicy(config, dataset_stats=force_stats()).eval()
    window = {"observation.state": torch.zeros(1, 2, 2), "observation.environment_state": torch.zeros(1, 2, 6)}
    with pytest.raises(ValueError, match="needs a step force model"):
        policy.chunk_guidance(window)
    with pytest.raises(ValueError, match="force_position_dims"):
        make_config(input_features=FORCE_INPUTS, step_force_model=True)
    with pytest.raises(ValueError, match="guard_each_step"):
        GuidanceConfig(guard_each_step=1).validate()
    for name in ("guard_force_fraction", "replan_force_fraction"):
        for fraction in (0.0, 1.5, float("nan"), True):
            with pytest.raises(ValueError, match=name):
                GuidanceConfig(**{name: fraction}).validate()


@pytest.mark.parametrize("predicted", [True, False])
def test_replan_on_predicted_force_replans_before_a_planned_action_presses_over_the_limit(predicted):
    config, policy = step_guard_policy(replan_on_predicted_force=predicted)
    obs = {"observation.state": torch.full((1, 2), 1.0), "observation.environment_state": torch.zeros(1, 6),
           "observation.force": torch.full((1, 1), -1.0)}  # measured: 0 N, under the limit
    with torch.inference_mode():
        policy.reset()
        policy.select_action(obs)
        left = len(policy._queues["action"])
        policy._queues["action"][0] = torch.ones(1, 3)  # at the tool (5 m): h_phi predicts 0 N
        policy.select_action(obs)
        assert len(policy._queues["action"]) == left - 1  # under the limit: the chunk goes on
        policy._queues["action"][0] = torch.zeros(1, 3)  # 2.5 m below the tool: 2,500 N predicted
        policy.select_action(obs)
        assert len(policy._queues["action"]) == (config.n_action_steps - 1 if predicted else left - 2)


def test_value_guidance_through_h_phi_reads_each_step_from_the_last_commanded_position():
    config, policy = step_guard_policy(value_force_model="h_phi")
    state = torch.tensor([[1.0, 1.0] + [0.0] * 6])  # the tool measured at the top of its range
    chunk = torch.tensor([[[0.998] * 3, [0.998] * 3, [0.996] * 3]])
    force = policy.forces.chunk_step_force(state[:, None])(chunk)[0]
    # step 0: 2 mm below the measured tool; step 1: where step 0 put it; step 2: 2 mm below step 1
    assert torch.allclose(force, torch.tensor([2.0, 0.0, 2.0]), atol=0.1)
    cost = policy.guidance.costs.cost_fn([Preference(force_threshold=1.0)], state, only="force")
    x0 = torch.ones(1, config.horizon, 3)  # at the tool: h_phi predicts 0 N at every step
    assert float(cost(x0)) == 0.0
    x0[:, config.n_obs_steps] = 0.998  # the first executed step presses 2 N against a limit of 1
    assert float(cost(x0)) > 0.0
    x0.requires_grad_(True)
    cost(x0).sum().backward()
    assert float(x0.grad[:, config.n_obs_steps, 0]) < 0  # guidance raises the pressing command


@pytest.mark.parametrize("fraction", [1.0, 0.5])
def test_replan_on_predicted_force_replans_at_a_fraction_of_the_limit(fraction):
    config, policy = step_guard_policy(replan_on_predicted_force=True, replan_force_fraction=fraction)
    obs = {"observation.state": torch.full((1, 2), 1.0), "observation.environment_state": torch.zeros(1, 6),
           "observation.force": torch.full((1, 1), -1.0)}
    with torch.inference_mode():
        policy.reset()
        policy.select_action(obs)
        left = len(policy._queues["action"])
        policy._queues["action"][0] = torch.full((1, 3), 0.998)  # 2 mm below the tool: 2 N of the 3 allowed
        assert 1.9 < float(policy.forces.step_force(policy.forces.state_features(policy.queued_window()))(
            policy._queues["action"][0])) < 2.1
        policy.select_action(obs)
    # under the limit, over half of it: only the margin replans
    assert len(policy._queues["action"]) == (left - 1 if fraction == 1.0 else config.n_action_steps - 1)


@pytest.mark.parametrize("sampler", ["dp", "value"])
def test_h_phi_state_is_built_only_where_a_force_check_reads_it(sampler, monkeypatch):
    config, policy = step_guard_policy(replan_on_predicted_force=True)
    config.sampler = sampler
    obs = {"observation.state": torch.full((1, 2), 1.0), "observation.environment_state": torch.zeros(1, 6),
           "observation.force": torch.full((1, 1), -1.0)}
    built = []
    features = policy.forces.state_features
    monkeypatch.setattr(policy.forces, "state_features", lambda *a, **k: built.append(1) or features(*a, **k))
    with torch.inference_mode():
        policy.reset()
        policy.select_action(obs)  # plans a chunk
        policy._queues["action"][0] = torch.ones(1, 3)  # at the tool: h_phi predicts 0 N, no replan
        built.clear()
        policy.select_action(obs)  # executes it: only the predicted-excess check reads h_phi
    assert len(built) == (1 if sampler == "value" else 0)


@pytest.mark.parametrize("name,setting,bad", [("replan_on_predicted_force", True, "yes"),
                                               ("value_force_model", "h_phi", "transition")])
def test_settings_reading_h_phi_need_a_step_force_model(name, setting, bad):
    config = make_config(input_features=FORCE_INPUTS, force_model="contact", force_position_dims=[0, 1],
                         sampler="value", guidance=GuidanceConfig(**{name: setting},
                                                                  preference={"force_threshold": 3.0}))
    policy = RagDiffPolicy(config, dataset_stats=force_stats()).eval()
    window = {"observation.state": torch.zeros(1, 2, 2), "observation.environment_state": torch.zeros(1, 2, 6)}
    with pytest.raises(ValueError, match=f"{name}` needs a step force model"):
        policy.chunk_guidance(window)
    with pytest.raises(ValueError, match=name):
        GuidanceConfig(**{name: bad}).validate()
