"""Unit tests of the ragdiff policy: shapes, memory tokens, determinism, save/load, validation."""

import dataclasses

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_ragdiff.configuration_ragdiff import RagDiffConfig
from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy
from lerobot_ragdiff.sampling import ChunkGuidance, sample_actions

STATE, ENV, ACT = "observation.state", "observation.environment_state", "action"


def make_config(cameras: int = 0, **overrides) -> RagDiffConfig:
    inputs = {STATE: PolicyFeature(FeatureType.STATE, (2,)), ENV: PolicyFeature(FeatureType.ENV, (6,))}
    for i in range(cameras):
        inputs[f"observation.images.cam{i}"] = PolicyFeature(FeatureType.VISUAL, (3, 64, 64))
    kwargs = dict(
        device="cpu", d_model=32, n_layers=2, n_heads=2, dim_feedforward=64, horizon=8, n_action_steps=4,
        n_obs_steps=2, num_inference_steps=5, pretrained_backbone_weights=None, dropout=0.0,
        spatial_softmax_num_keypoints=8, input_features=inputs,
        output_features={ACT: PolicyFeature(FeatureType.ACTION, (3,))},
    )
    kwargs.update(overrides)
    return RagDiffConfig(**kwargs)


def make_batch(config: RagDiffConfig, b: int = 3, with_time: bool = True) -> dict:
    t = (config.n_obs_steps,) if with_time else ()
    batch = {STATE: torch.randn(b, *t, 2), ENV: torch.randn(b, *t, 6)}
    for key in config.image_features:
        batch[key] = torch.rand(b, *t, 3, 64, 64)
    return batch


@pytest.mark.parametrize("cameras", [0, 1, 2])
@pytest.mark.parametrize("layout", ["per_modality", "per_step"])
def test_shapes_and_all_parameters_train(cameras, layout):
    config = make_config(cameras, obs_token_layout=layout)
    policy = RagDiffPolicy(config)
    batch = make_batch(config)
    batch[ACT] = torch.randn(3, config.horizon, 3)
    batch["action_is_pad"] = torch.zeros(3, config.horizon, dtype=torch.bool)
    loss, info = policy.forward(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert "diffusion_loss" in info
    loss.backward()
    # DDP rejects parameters without gradient: every parameter must take part in the loss.
    unused = [n for n, p in policy.named_parameters() if p.grad is None]
    assert unused == []

    policy.eval()
    chunk = policy.predict_action_chunk(make_batch(config))
    assert chunk.shape == (3, config.n_action_steps, 3)
    tokens = policy.model.context_tokens(policy.stack_images(make_batch(config)))
    per_step = 1 if layout == "per_step" else 2 + cameras
    assert tokens.shape == (3, config.n_obs_steps * per_step, config.d_model)


@pytest.mark.parametrize("layers", [0, 1])
def test_obs_encoder_mixes_the_context_tokens(layers):
    torch.manual_seed(0)
    config = make_config(obs_encoder_layers=layers)
    policy = RagDiffPolicy(config)
    batch = make_batch(config)
    batch[ACT] = torch.randn(3, config.horizon, 3)
    policy.forward(batch)[0].backward()
    assert [n for n, p in policy.named_parameters() if p.grad is None] == []
    assert any(".encoder." in n for n, _ in policy.named_parameters()) is bool(layers)
    policy.eval()
    moved = dict(batch, **{STATE: batch[STATE] + 1.0})
    tokens, tokens_moved = policy.model.context_tokens(batch), policy.model.context_tokens(moved)
    env_tokens = slice(1, None, 2)  # per_modality, step-major: state, env, state, env
    # Without the encoder a state change cannot reach the environment-state tokens; with it, it does.
    assert torch.allclose(tokens[:, env_tokens], tokens_moved[:, env_tokens]) is (layers == 0)


def test_select_action_queue_semantics():
    config = make_config()
    policy = RagDiffPolicy(config).eval()
    calls = []
    original = policy.model.sample_chunk
    policy.model.sample_chunk = lambda *a, **k: calls.append(1) or original(*a, **k)
    for _ in range(2 * config.n_action_steps):
        action = policy.select_action(make_batch(config, b=2, with_time=False))
        assert action.shape == (2, 3)
    assert len(calls) == 2  # one chunk per n_action_steps actions
    policy.reset()
    assert all(len(q) == 0 for q in policy._queues.values())


def test_prompt_tokens_change_prediction_and_none_does_not():
    torch.manual_seed(0)
    config = make_config()
    model = RagDiffPolicy(config).eval().model
    context = model.context_tokens(make_batch(config))
    noise = torch.randn(3, config.horizon, 3)
    t = torch.full((3,), 3)
    base = model.denoiser(noise, t, model.denoiser.memory_kv(context))
    same = model.denoiser(noise, t, model.denoiser.memory_kv(context, None))
    prompt = torch.randn(3, 5, config.d_model)
    prompted = model.denoiser(noise, t, model.denoiser.memory_kv(context, prompt))
    torch.testing.assert_close(base, same, rtol=0, atol=0)
    assert (prompted - base).abs().max() > 1e-3
    # Whole-chunk sampling too, under the same noise.
    torch.manual_seed(1)
    a = sample_actions(model, context, None, noise=noise)
    torch.manual_seed(1)
    b = sample_actions(model, context, ChunkGuidance(prompt=prompt), "iatten", noise=noise)
    assert (a - b).abs().max() > 1e-3


def test_memory_kv_does_not_depend_on_denoising_step():
    # The cached keys/values are computed from the memory alone; the step enters via the action tokens.
    config = make_config()
    model = RagDiffPolicy(config).eval().model
    context = model.context_tokens(make_batch(config))
    kv = model.denoiser.memory_kv(context)
    x = torch.randn(3, config.horizon, 3)
    out_1 = model.denoiser(x, torch.full((3,), 1), kv)
    out_50 = model.denoiser(x, torch.full((3,), 50), kv)
    assert (out_1 - out_50).abs().max() > 1e-4
    kv_again = model.denoiser.memory_kv(context)
    for (k1, v1), (k2, v2) in zip(kv, kv_again, strict=True):
        torch.testing.assert_close(k1, k2)
        torch.testing.assert_close(v1, v2)


def test_seeded_determinism():
    config = make_config(cameras=1)
    policy = RagDiffPolicy(config).eval()
    batch = make_batch(config)
    torch.manual_seed(42)
    a = policy.predict_action_chunk(batch)
    torch.manual_seed(42)
    b = policy.predict_action_chunk(batch)
    torch.manual_seed(43)
    c = policy.predict_action_chunk(batch)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert (a - c).abs().max() > 1e-4


def test_save_load_round_trip(tmp_path):
    config = make_config(cameras=1, d_model=48, n_heads=4, obs_token_layout="per_step")
    policy = RagDiffPolicy(config).eval()
    policy.save_pretrained(tmp_path)
    loaded = RagDiffPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config.pretrained_path == tmp_path  # LeRobot records where a config was loaded from
    assert dataclasses.replace(loaded.config, pretrained_path=None) == policy.config
    ref, got = policy.state_dict(), loaded.state_dict()
    assert ref.keys() == got.keys()
    for key in ref:
        torch.testing.assert_close(ref[key], got[key], rtol=0, atol=0, equal_nan=True)
    batch = make_batch(config)
    torch.manual_seed(0)
    a = policy.predict_action_chunk(batch)
    torch.manual_seed(0)
    b = loaded.predict_action_chunk(batch)
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_lerobot_warmup_ema_is_chi_et_al_schedule():
    """`--ema.type=warmup` with its defaults averages as diffusers' EMAModel with Chi et al.'s settings."""
    from diffusers.training_utils import EMAModel
    from lerobot.optim.ema import EMA, WarmupEMAConfig

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 2))
    reference = EMAModel(net.parameters(), decay=0.9999, min_decay=0.0, update_after_step=0, use_ema_warmup=True,
                         inv_gamma=1.0, power=0.75)
    average = EMA(net, WarmupEMAConfig())
    for _ in range(30):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        reference.step(net.parameters())
        average.step(net)
    for want, (name, trained) in zip(reference.shadow_params, net.named_parameters(), strict=True):
        torch.testing.assert_close(average.averages[name], want, rtol=0, atol=1e-6)
        assert (average.averages[name] - trained).abs().max() > 0.1  # an average, not a copy of the last weights


def test_lerobot_ema_weights_are_what_a_saved_ema_checkpoint_samples_with(tmp_path):
    """LeRobot's EMA averages every trainable weight of the policy (no copy of its own outside them), and the
    folder saved with the averages swapped in (as `pretrained_model_ema/`) samples with them."""
    from lerobot.optim.ema import EMA, WarmupEMAConfig

    config = make_config()
    policy = RagDiffPolicy(config).train()
    ema = EMA(policy, WarmupEMAConfig())
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-2)
    batch = make_batch(config)
    batch[ACT] = torch.randn(3, config.horizon, 3)
    batch["action_is_pad"] = torch.zeros(3, config.horizon, dtype=torch.bool)
    for _ in range(3):
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        ema.step(policy)
    policy.eval()
    window = make_batch(config)
    torch.manual_seed(0)
    trained = policy.predict_action_chunk(window)
    with ema.average_parameters(policy):
        torch.manual_seed(0)
        averaged = policy.predict_action_chunk(window)
        policy.save_pretrained(tmp_path)
    assert (averaged - trained).abs().max() > 1e-4
    loaded = RagDiffPolicy.from_pretrained(tmp_path).eval()
    for name, value in loaded.named_parameters():
        torch.testing.assert_close(value, ema.averages[name], rtol=0, atol=0)
    torch.manual_seed(0)
    torch.testing.assert_close(loaded.predict_action_chunk(window), averaged, rtol=0, atol=0)


@pytest.mark.parametrize("flag", ["--use_ema=true", "--ema_power=0.5", "--ema_max_decay=0.99"])
def test_the_removed_ema_flags_are_refused_naming_lerobots_ema(flag):
    """On the command line (as `lerobot-train` parses `--policy.*`) and in Python."""
    import draccus

    wanted = r"use_ema` was removed.*--ema\.type=warmup.*pretrained_model_ema"
    with pytest.raises(draccus.utils.DecodingError, match=wanted):
        draccus.parse(RagDiffConfig, args=[flag, "--device=cpu"])
    name, value = flag[2:].split("=")
    with pytest.raises(ValueError, match=wanted):
        make_config(**{name: float(value) if name != "use_ema" else value == "true"})


def test_a_config_saved_before_the_ema_removal_loads_unless_it_trained_with_ema(tmp_path):
    import json

    import draccus

    policy = RagDiffPolicy(make_config())
    policy.config.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    saved.pop("type")
    for trained_with_ema in (False, True):
        legacy = tmp_path / f"legacy_{trained_with_ema}.json"
        legacy.write_text(json.dumps(saved | {"use_ema": trained_with_ema, "ema_power": 0.75, "ema_max_decay": 0.9999}))
        with draccus.config_type("json"):
            if trained_with_ema:
                with pytest.raises(draccus.utils.DecodingError, match=r"--ema\.type=warmup"):
                    draccus.parse(RagDiffConfig, legacy, args=[])
            else:
                config = draccus.parse(RagDiffConfig, legacy, args=[])
                assert (config.use_ema, config.ema_power, config.ema_max_decay) == (None, None, None)


def test_prompt_training_uses_a_neighbour_of_another_episode_and_masks_the_rest():
    config = make_config(prompt_training=1.0)
    policy = RagDiffPolicy(config).train()
    model = policy.model
    b = 6
    batch = make_batch(config, b=b)
    batch[ACT] = torch.randn(b, config.horizon, 3)
    episodes = torch.tensor([0, 0, 1, 1, 2, 2])
    context = model.context_tokens(batch)
    prompt, mask = model._training_prompts(context, batch[ACT], episodes)
    t_c = context.shape[1]
    assert prompt.shape == (b, t_c + config.horizon, config.d_model) and mask.all()
    # Each prompt is the tokenised window + chunk of a sample from another episode, the way I-Atten
    # tokenises a retrieved snippet.
    for i in range(b):
        matches = [j for j in range(b) if torch.equal(prompt[i, :t_c], context[j])]
        assert matches and all(episodes[j] != episodes[i] for j in matches)
        j = matches[0]
        torch.testing.assert_close(prompt[i, t_c:], model.denoiser.embed_actions(batch[ACT][j : j + 1])[0])
    # A batch of one episode has no neighbour: no sample is prompted (every prompt token masked out).
    _, mask = model._training_prompts(context, batch[ACT], torch.zeros(b, dtype=torch.long))
    assert mask[:, :t_c].all() and not mask[:, t_c:].any()
    # Masked prompt tokens change nothing: the denoiser's output equals the prompt-free one.
    prompt, mask = model._training_prompts(context, batch[ACT], torch.zeros(b, dtype=torch.long))
    noisy, k = torch.randn(b, config.horizon, 3), torch.randint(0, 100, (b,))
    masked = model.denoiser(noisy, k, model.denoiser.memory_kv(context, prompt), mask)
    torch.testing.assert_close(masked, model.denoiser(noisy, k, model.denoiser.memory_kv(context)))
    batch["episode_index"] = episodes
    loss = model.compute_loss(batch)
    loss.backward()
    assert torch.isfinite(loss) and model.denoiser.action_embed.weight.grad is not None
    # Off in eval mode and by default.
    policy.config.prompt_training = 1.0
    policy.eval()
    assert model._training_prompts(context, batch[ACT], episodes) == (None, None)


@pytest.mark.parametrize(
    "overrides, field",
    [
        ({"d_model": 30, "n_heads": 4}, "d_model"),
        ({"n_layers": 0}, "n_layers"),
        ({"dropout": 1.5}, "dropout"),
        ({"obs_token_layout": "grid"}, "obs_token_layout"),
        ({"n_action_steps": 20}, "n_action_steps"),
        ({"num_inference_steps": 1000}, "num_inference_steps"),
        ({"noise_scheduler_type": "PNDM"}, "noise_scheduler_type"),
        ({"prompt_training": 1.5}, "prompt_training"),
        ({"prompt_training": -0.1}, "prompt_training"),
        ({"obs_encoder_layers": -1}, "obs_encoder_layers"),
    ],
)
def test_validation_names_the_bad_field(overrides, field):
    with pytest.raises(ValueError, match=field):
        make_config(**overrides)


def test_registered_under_policy_type():
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    assert PreTrainedConfig.get_choice_class("ragdiff") is RagDiffConfig
    assert get_policy_class("ragdiff") is RagDiffPolicy
    pre, post = make_pre_post_processors(make_config())
    assert pre is not None and post is not None


def test_checkpoints_saved_before_the_force_models_had_their_module_load():
    """The embedded demo checkpoint names g_phi's weights `force_head.*` (now `forces.force_head.*`)."""
    from pathlib import Path

    from safetensors.torch import load_file

    import lerobot_ragdiff

    checkpoint = Path(lerobot_ragdiff.__file__).parent / "demo_assets" / "checkpoint"
    saved = load_file(checkpoint / "model.safetensors")
    assert any(k.startswith("force_head.") for k in saved)
    state = RagDiffPolicy.from_pretrained(checkpoint).state_dict()
    for key, value in saved.items():
        key = f"forces.{key}" if key.startswith("force_head.") else key
        torch.testing.assert_close(state[key], value, rtol=0, atol=0)
