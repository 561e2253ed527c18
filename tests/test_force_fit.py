"""Fitting a checkpoint's contact force model further on its dataset's frames (force_fit.py)."""

import math

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_ragdiff.force_fit import fit_force_head, fit_step_force_head, load_columns, save_fitted
from lerobot_ragdiff.modeling_ragdiff import OBS_ENV_STATE, OBS_FORCE, OBS_STATE, RagDiffPolicy
from lerobot_ragdiff.scripts import fit_force
from test_policy import make_config

STIFFNESS = 500.0  # N/m: a sponge pressed into a surface at height h by (h - z)
FEATURES = {OBS_STATE: PolicyFeature(FeatureType.STATE, (3,)), OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (1,)),
            OBS_FORCE: PolicyFeature(FeatureType.STATE, (1,))}


def sponge_frames(n: int = 600, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    state = rng.uniform([-0.2, -0.2, 0.80], [0.2, 0.2, 1.0], (n, 3))
    surface = rng.uniform(0.85, 0.95, (n, 1))
    force = STIFFNESS * np.clip(surface - state[:, 2:], 0.0, None)
    return {OBS_STATE: state, OBS_ENV_STATE: surface, OBS_FORCE: force, "action": state.copy()}


def contact_policy(frames, **overrides) -> RagDiffPolicy:
    stats = {k: {name: torch.tensor(getattr(v, name)(0), dtype=torch.float32) for name in ("min", "max", "mean", "std")}
             for k, v in frames.items()}
    config = make_config(**({"input_features": FEATURES, "force_model": "contact", "force_position_dims": [0, 1, 2]}
                            | overrides))
    torch.manual_seed(0)
    return RagDiffPolicy(config, dataset_stats=stats).eval()


def slope_n_per_mm(policy, frames) -> float:
    """Median d(predicted force)/d(height) over frames in contact, as guidance's gradient sees it."""
    s = policy.stats
    state = s.normalize(torch.tensor(frames[OBS_STATE], dtype=torch.float32), OBS_STATE).requires_grad_(True)
    env = s.normalize(torch.tensor(frames[OBS_ENV_STATE], dtype=torch.float32), OBS_ENV_STATE)
    force = s.unnormalize(policy.forces.force_head(state, env)[:, None], OBS_FORCE)
    (grad,) = torch.autograd.grad(force.sum(), state)
    per_m = 2.0 / float(frames[OBS_STATE][:, 2].max() - frames[OBS_STATE][:, 2].min())  # MIN_MAX to [-1, 1]
    in_contact = frames[OBS_FORCE][:, 0] > 1.0
    return float(np.median(grad[:, 2].numpy()[in_contact])) * per_m / 1000.0


def test_fitting_learns_the_contact_stiffness_and_touches_nothing_else():
    frames = sponge_frames()
    policy = contact_policy(frames)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    fit = fit_force_head(policy, frames, steps=1500, lr=3e-3, progress=False)
    assert fit["frames"] == 600 and fit["mse_after"] < 0.2 * fit["mse_before"]
    # The spring: -0.5 N/mm (pressing deeper raises the force); an untrained head is nowhere near.
    assert slope_n_per_mm(policy, frames) == pytest.approx(-STIFFNESS / 1000.0, rel=0.3)
    after = policy.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("forces.force_head.") for k in changed)


def test_fitted_checkpoint_is_written_beside_the_source_and_reloads(tmp_path):
    frames = sponge_frames()
    policy = contact_policy(frames)
    source, out = tmp_path / "ckpt", tmp_path / "fitted"
    policy.save_pretrained(source)
    (source / "policy_preprocessor.json").write_text("{}")  # another file of a pretrained_model folder
    original = (source / "model.safetensors").read_bytes()
    fit_force_head(policy, frames, steps=50, progress=False)
    with pytest.raises(ValueError, match="must differ"):
        save_fitted(policy, source, source)
    with pytest.raises(ValueError, match="inside the checkpoint"):
        save_fitted(policy, source, source / "fitted")
    save_fitted(policy, source, out)
    assert (source / "model.safetensors").read_bytes() == original
    assert (out / "policy_preprocessor.json").read_text() == "{}"
    reloaded = RagDiffPolicy.from_pretrained(out).eval()
    x = torch.zeros(4, 3)
    env = torch.zeros(4, 1)
    assert torch.allclose(reloaded.forces.force_head(x, env), policy.forces.force_head(x, env))


def test_bad_input_is_named():
    frames = sponge_frames(n=40)
    policy = contact_policy(frames)
    with pytest.raises(ValueError, match="no `observation.force` column"):
        fit_force_head(policy, {k: v for k, v in frames.items() if k != OBS_FORCE}, steps=1, progress=False)
    bad = dict(frames, **{OBS_FORCE: frames[OBS_FORCE].copy()})
    bad[OBS_FORCE][3] = math.nan
    with pytest.raises(ValueError, match="NaN or infinite values in 1 frames"):
        fit_force_head(policy, bad, steps=1, progress=False)
    with pytest.raises(ValueError, match="2 dimensions in the dataset but 3"):
        fit_force_head(policy, dict(frames, **{OBS_STATE: frames[OBS_STATE][:, :2]}), steps=1, progress=False)
    for kwargs, match in (({"steps": 0}, "steps"), ({"steps": True}, "steps"), ({"steps": 1, "lr": -1e-3}, "lr"),
                          ({"steps": 1, "lr": math.nan}, "lr"), ({"steps": 1, "batch_size": 0}, "batch_size")):
        with pytest.raises(ValueError, match=match):
            fit_force_head(policy, frames, progress=False, **kwargs)
    with pytest.raises(ValueError, match="no frames"):
        fit_force_head(policy, {k: v[:0] for k, v in frames.items()}, steps=1, progress=False)
    transition = contact_policy(frames, force_model="transition", force_position_dims=None)
    with pytest.raises(ValueError, match="Only a contact force model"):
        fit_force_head(transition, frames, steps=1, progress=False)


def test_cli_reads_a_lerobot_dataset_and_names_a_bad_path(tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frames = sponge_frames(n=60)
    features = {k: {"dtype": "float32", "shape": (v.shape[1],), "names": None} for k, v in frames.items()}
    ds = LeRobotDataset.create(repo_id="local/sponge", fps=10, features=features, root=tmp_path / "data",
                               use_videos=False)
    for episode in range(2):
        for i in range(episode * 30, episode * 30 + 30):
            ds.add_frame({k: v[i].astype(np.float32) for k, v in frames.items()} | {"task": "Wipe."})
        ds.save_episode()
    ds.finalize()
    columns = load_columns(tmp_path / "data")
    assert np.allclose(columns[OBS_FORCE].reshape(-1), frames[OBS_FORCE].reshape(-1), atol=1e-4)
    assert np.array_equal(columns["episode_index"], np.repeat([0, 1], 30))

    contact_policy(frames).save_pretrained(tmp_path / "ckpt")
    fit_force.main([f"--policy.path={tmp_path / 'ckpt'}", f"--dataset.root={tmp_path / 'data'}",
                    f"--output_dir={tmp_path / 'out'}", "--steps=5"])
    assert "fitted for 5 steps on 60 frames" in capsys.readouterr().out
    assert (tmp_path / "out" / "model.safetensors").is_file()
    with pytest.raises(SystemExit, match="must differ"):
        fit_force.main([f"--policy.path={tmp_path / 'ckpt'}", f"--dataset.root={tmp_path / 'data'}",
                        f"--output_dir={tmp_path / 'ckpt'}", "--steps=5"])
    with pytest.raises(SystemExit, match="not a LeRobotDataset"):
        fit_force.main([f"--policy.path={tmp_path / 'ckpt'}", f"--dataset.root={tmp_path}",
                        f"--output_dir={tmp_path / 'out2'}"])
    for args, match in (([f"--dataset.root={tmp_path / 'data'}", "--rollouts=2", "--env.task=BedBathing-v0"], "not both"),
                        (["--rollouts=2"], "needs `--env.task`"), (["--rollouts=-1"], ">= 0"), ([], "Give `--dataset.root`"),
                        (["--rollouts=2", "--env.task=Nope"], "Unknown benchmark task 'Nope'"),
                        (["--rollouts=2", "--env.task=BedBathing,ShelfCleaning"], "names one task"),
                        ([f"--dataset.root={tmp_path / 'data'}", "--rollout_force_cap=5"], "give both or neither"),
                        (["--rollouts=2", "--env.task=BedBathing", "--rollout_force_cap=lots"], "positive force or 'demos'"),
                        (["--rollouts=2", "--env.task=BedBathing", "--rollout_force_cap=-3"], "positive, finite")):
        with pytest.raises(SystemExit, match=match):
            fit_force.main([f"--policy.path={tmp_path / 'ckpt'}", f"--output_dir={tmp_path / 'out3'}", *args])


ARM_STIFFNESS = 800.0  # N/m: a position-controlled arm pressing with the command's offset below the tool


def arm_pairs(n: int = 800, seed: int = 0) -> dict[str, np.ndarray]:
    """(s_t, a_t, f_{t+1}) of an arm whose force follows the commanded offset below the measured tool."""
    rng = np.random.default_rng(seed)
    state = rng.uniform([-0.2, -0.2, 0.80], [0.2, 0.2, 1.0], (n, 3))
    action = state + rng.uniform(-0.03, 0.03, (n, 3))
    force = ARM_STIFFNESS * np.clip(state[:, 2:] - action[:, 2:], 0.0, None)
    return {OBS_STATE: state, OBS_ENV_STATE: rng.uniform(0.85, 0.95, (n, 1)), OBS_FORCE: force, "action": action}


def test_step_force_model_is_added_fitted_on_pairs_and_reloads(tmp_path):
    pairs = arm_pairs()
    policy = contact_policy(pairs)
    assert policy.forces.step_force_head is None
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    fit = fit_step_force_head(policy, pairs, steps=1500, lr=3e-3, progress=False)
    assert fit["frames"] == 800 and fit["mse_after"] < 0.1 * fit["mse_before"]
    assert policy.config.step_force_model and policy.forces.step_force_head is not None
    after = policy.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # only the new head is new
    # Its slope in the commanded height, in contact: about -0.8 N/mm (commanding deeper presses harder).
    s = policy.stats
    state = torch.cat([s.normalize(torch.tensor(pairs[k], dtype=torch.float32), k) for k in (OBS_STATE, OBS_ENV_STATE)], -1)
    action = s.normalize(torch.tensor(pairs["action"], dtype=torch.float32), "action").requires_grad_(True)
    assert fit["scale"] == policy.config.step_force_scale == pytest.approx(pairs[OBS_FORCE].max())
    force = policy.forces.step_force(state)(action)  # physical units, as replanning and the guardrail read it
    (grad,) = torch.autograd.grad(force.sum(), action)
    per_m = 2.0 / float(pairs["action"][:, 2].max() - pairs["action"][:, 2].min())
    pressing = pairs[OBS_FORCE][:, 0] > 2.0
    slope = float(np.median(grad[:, 2].numpy()[pressing])) * per_m / 1000.0
    assert slope == pytest.approx(-ARM_STIFFNESS / 1000.0, rel=0.3)
    policy.save_pretrained(tmp_path / "fitted")
    reloaded = RagDiffPolicy.from_pretrained(tmp_path / "fitted").eval()
    assert reloaded.config.step_force_model and reloaded.config.step_force_scale == policy.config.step_force_scale
    with torch.no_grad():
        inputs = policy.forces.step_force_inputs(state[:5], action[:5].detach())
        assert torch.allclose(reloaded.forces.step_force_head(*inputs), policy.forces.step_force_head(*inputs))


def test_step_force_fit_caps_spikes_far_above_the_data():
    pairs = arm_pairs()
    policy = contact_policy(pairs)  # normalised by the clean forces, as by a checkpoint's demonstrations
    cap = float(pairs[OBS_FORCE].max())
    spiked = dict(pairs, **{OBS_FORCE: pairs[OBS_FORCE].copy()})
    spiked[OBS_FORCE][::20] = 1000.0 * cap  # one pair in 20, as a wedged contact's
    raw = spiked[OBS_FORCE].copy()
    fit = fit_step_force_head(policy, spiked, steps=1500, lr=3e-3, progress=False, force_cap=cap)
    assert fit["capped"] == pytest.approx(0.05) and np.array_equal(spiked[OBS_FORCE], raw)  # the pairs kept
    assert fit["mse_after"] < 0.1 * fit["mse_before"] and fit["mse_after"] < 0.05
    assert fit["scale"] == cap
    uncapped = contact_policy(pairs)
    fit_step_force_head(uncapped, spiked, steps=1500, lr=3e-3, progress=False)
    assert uncapped.config.step_force_scale == 1000.0 * cap  # the spikes set its range
    clean = pressing_error(policy, pairs)
    assert clean < 0.1 * cap and pressing_error(uncapped, pairs) > 3.0 * clean
    for bad in (-1.0, 0.0, math.nan, math.inf, True):
        with pytest.raises(ValueError, match="`force_cap` must be a positive, finite force"):
            fit_step_force_head(contact_policy(pairs), pairs, steps=1, progress=False, force_cap=bad)


def pressing_error(policy, pairs) -> float:
    """h_phi's mean absolute error (physical force) over the pairs that press, as replanning reads it."""
    s = policy.stats
    state = torch.cat([s.normalize(torch.tensor(pairs[k], dtype=torch.float32), k) for k in (OBS_STATE, OBS_ENV_STATE)], -1)
    action = s.normalize(torch.tensor(pairs["action"], dtype=torch.float32), "action")
    with torch.no_grad():
        force = policy.forces.step_force(state)(action).numpy()
    pressing = pairs[OBS_FORCE][:, 0] > 2.0
    return float(np.abs(force - pairs[OBS_FORCE][:, 0])[pressing].mean())


def test_step_force_model_resolves_forces_where_the_statistics_span_spikes(tmp_path):
    # A DAgger base: its force statistics hold its rollouts' spikes (orders of magnitude above users'
    # limits), h_phi is fitted on forces capped at the demonstrations' highest.
    pairs = arm_pairs()
    cap = float(pairs[OBS_FORCE].max())
    stats_frames = dict(pairs, **{OBS_FORCE: np.r_[pairs[OBS_FORCE], [[1000.0 * cap]]]})
    policy = contact_policy(stats_frames)
    fit_step_force_head(policy, pairs, steps=1500, lr=3e-3, progress=False, force_cap=cap)
    assert pressing_error(policy, pairs) < 0.1 * cap
    # Predictions keep meaning a force after a reload, where the training-time loss reads the same target.
    policy.save_pretrained(tmp_path / "fitted")
    reloaded = RagDiffPolicy.from_pretrained(tmp_path / "fitted").eval()
    assert reloaded.config.step_force_scale == cap
    assert pressing_error(reloaded, pairs) == pytest.approx(pressing_error(policy, pairs))
    force = policy.stats.normalize(torch.tensor([[cap], [0.5 * cap]]), OBS_FORCE)
    assert torch.allclose(policy.forces.step_force_target(force), torch.tensor([[1.0], [0.5]]), atol=1e-3)
    for bad in (-1.0, 0.0, math.inf, math.nan, True, "big"):
        with pytest.raises(ValueError, match="`step_force_scale` must be a positive, finite force"):
            make_config(step_force_scale=bad)


def test_step_force_fit_names_bad_input():
    pairs = arm_pairs(n=20)
    policy = contact_policy(pairs)
    bad = dict(pairs, action=pairs["action"].copy())
    bad["action"][2, 1] = math.nan
    with pytest.raises(ValueError, match="`action` holds NaN"):
        fit_step_force_head(policy, bad, steps=1, progress=False)
    with pytest.raises(ValueError, match="one action of 3 dimensions"):
        fit_step_force_head(policy, dict(pairs, action=pairs["action"][:, :2]), steps=1, progress=False)
    with pytest.raises(ValueError, match="steps"):
        fit_step_force_head(policy, pairs, steps=0, progress=False)
    transition = contact_policy(pairs, force_model="transition", force_position_dims=None)
    with pytest.raises(ValueError, match="force_position_dims"):
        fit_step_force_head(transition, pairs, steps=1, progress=False)
    assert policy.forces.step_force_head is None  # nothing was added by a refused fit


def shelf_frames(n: int, low: float, high: float, seed: int) -> dict[str, np.ndarray]:
    """Sponge frames over a surface point (x0, y0, h) per frame, the tool within 10 cm above/below."""
    rng = np.random.default_rng(seed)
    point = np.c_[rng.uniform(-0.1, 0.1, (n, 2)), rng.uniform(low, high, (n, 1))]
    state = point + rng.uniform([-0.2, -0.2, -0.04], [0.2, 0.2, 0.06], (n, 3))
    force = STIFFNESS * np.clip(point[:, 2:] - state[:, 2:], 0.0, None)
    return {OBS_STATE: state, OBS_ENV_STATE: point, OBS_FORCE: force, "action": state.copy()}


def test_anchored_contact_model_reads_the_tool_relative_to_the_scene():
    features = FEATURES | {OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (3,))}
    train, held_out = shelf_frames(800, 0.80, 0.90, 0), shelf_frames(300, 0.92, 0.98, 1)  # surfaces never seen
    stats_frames = {k: np.concatenate([train[k], held_out[k]]) for k in train}
    errors = {}
    for anchors in (None, [0, 1, 2]):
        policy = contact_policy(stats_frames, input_features=features, force_anchor_dims=anchors)
        fit_force_head(policy, train, steps=600, lr=3e-3, progress=False)
        # g_phi as guidance calls it: commanded positions, from the chunk's state features.
        state = policy.stats.normalize(torch.tensor(held_out[OBS_STATE], dtype=torch.float32), OBS_STATE)
        env = policy.stats.normalize(torch.tensor(held_out[OBS_ENV_STATE], dtype=torch.float32), OBS_ENV_STATE)
        action = policy.stats.normalize(torch.tensor(held_out["action"], dtype=torch.float32)[:, None], "action")
        with torch.no_grad():
            predicted = policy.forces.chunk_force(torch.cat([state, env], -1)[:, None])(action)[:, 0].numpy()
            errors[anchors is not None] = float(np.abs(predicted - held_out[OBS_FORCE][:, 0]).mean())
        if anchors:  # moving the tool and the scene together leaves the force where it was
            shift = torch.tensor([0.05, -0.03, 0.02])
            moved = {k: torch.tensor(held_out[k], dtype=torch.float32) + shift for k in (OBS_STATE, OBS_ENV_STATE, "action")}
            state2 = policy.stats.normalize(moved[OBS_STATE], OBS_STATE)
            env2 = policy.stats.normalize(moved[OBS_ENV_STATE], OBS_ENV_STATE)
            with torch.no_grad():
                again = policy.forces.chunk_force(torch.cat([state2, env2], -1)[:, None])(
                    policy.stats.normalize(moved["action"][:, None], "action"))[:, 0].numpy()
            np.testing.assert_allclose(again, predicted, atol=1e-3)
    assert errors[True] < 0.5 * errors[False], errors


def test_anchor_dims_are_checked():
    features = FEATURES | {OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (3,))}
    frames = shelf_frames(10, 0.8, 0.9, 0)
    with pytest.raises(ValueError, match="3 per scene point"):
        contact_policy(frames, input_features=features, force_anchor_dims=[0, 1])
    with pytest.raises(ValueError, match="must index `observation.environment_state`"):
        contact_policy(frames, input_features=features, force_anchor_dims=[1, 2, 3])
    with pytest.raises(ValueError, match="belongs to `force_model=contact`"):
        make_config(input_features=features, force_anchor_dims=[0, 1, 2])


class _HoldStill:
    """A runner stand-in that commands the measured tool position (collect_step_pairs' interface)."""

    def __init__(self, policy):
        self.policy = policy

    def reset(self):
        self.policy.reset()

    def act(self, obs, task):
        return np.asarray(obs["agent_pos"][:3], dtype=np.float32)


def test_rollout_pairs_record_the_jittered_executed_action_and_the_force_after_it():
    import gymnasium as gym

    import gym_caregiving  # noqa: F401
    from lerobot_ragdiff.force_fit import PREVIOUS_STATE, collect_step_pairs

    env = gym.make("gym_caregiving/BedBathing-v0", obs_type="environment_state_agent_pos", max_episode_steps=6, disable_env_checker=True)
    runner = _HoldStill(contact_policy(arm_pairs(n=20)))
    try:
        pairs = collect_step_pairs(runner, env, seeds=[8000, 8001], noise_std=0.004, progress=False)
        still = collect_step_pairs(runner, env, seeds=[8000], noise_std=0.0, progress=False)
        with pytest.raises(ValueError, match="noise_std"):
            collect_step_pairs(runner, env, seeds=[8000], noise_std=-1.0, progress=False)
    finally:
        env.close()
    assert {k: v.shape for k, v in pairs.items()} == {OBS_STATE: (12, 11), PREVIOUS_STATE: (12, 11),
                                                     OBS_ENV_STATE: (12, 11), "action": (12, 3), OBS_FORCE: (12, 1)}
    # Each row's previous state is the row before's within an episode, its own at an episode's start.
    for first in (0, 6):
        np.testing.assert_array_equal(pairs[PREVIOUS_STATE][first], pairs[OBS_STATE][first])
        np.testing.assert_array_equal(pairs[PREVIOUS_STATE][first + 1:first + 6], pairs[OBS_STATE][first:first + 5])
    jitter = pairs["action"] - pairs[OBS_STATE][:, :3]
    assert 0.002 < jitter.std() < 0.008  # N(0, 4 mm) on the commanded position
    np.testing.assert_allclose(still["action"], still[OBS_STATE][:, :3], atol=1e-6)
    assert np.isfinite(pairs[OBS_FORCE]).all() and (pairs[OBS_FORCE] >= 0).all()


def test_rollouts_for_h_phi_are_sampled_as_the_benchmarks_cells_sample(tmp_path, monkeypatch):
    from pathlib import Path

    import lerobot_ragdiff
    from lerobot_ragdiff import force_fit as module
    from lerobot_ragdiff.bench.tasks import PUSHT, eval_sampling

    class Collected(Exception):
        pass

    seen = {}

    def collect(runner, env, seeds, noise_std, seed=0, progress=True):
        config = runner.policy.config
        seen.update(sampler=config.sampler, n_action_steps=config.n_action_steps,
                    num_inference_steps=config.num_inference_steps, seeds=list(seeds))
        raise Collected  # the rollouts themselves are collect_step_pairs' test's

    monkeypatch.setattr(module, "collect_step_pairs", collect)
    demo = Path(lerobot_ragdiff.__file__).parent / "demo_assets" / "checkpoint"  # a PushT checkpoint
    assert eval_sampling(PUSHT).get("num_inference_steps") not in (None, RagDiffPolicy.from_pretrained(demo).config.num_inference_steps)
    with pytest.raises(Collected):
        fit_force.main([f"--policy.path={demo}", "--rollouts=2", f"--env.task={PUSHT}",
                        f"--output_dir={tmp_path / 'out'}", "--steps=1"])
    assert seen == {"sampler": "dp", **eval_sampling(PUSHT), "seeds": [8000, 8001]}
