"""What h_phi reads besides the state and the action: the tool's last displacement (`step_force_motion`)
and its positions in a pushed object's frame (`step_force_frame_dims`)."""

import math
import re

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_ragdiff.force_fit import (PREVIOUS_STATE, fit_step_force_head, set_step_force_inputs,
                                       step_force_predictions)
from lerobot_ragdiff.modeling_ragdiff import OBS_ENV_STATE, OBS_FORCE, OBS_STATE, RagDiffPolicy
from lerobot_ragdiff.scripts import cli, fit_force
from test_policy import make_config

PLANAR = {OBS_STATE: PolicyFeature(FeatureType.STATE, (2,)), OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (8,)),
          OBS_FORCE: PolicyFeature(FeatureType.STATE, (1,))}
ACTION_2D = {"action": PolicyFeature(FeatureType.ACTION, (2,))}
HALF = 40.0  # px: half the side of the square the tool pushes
PUSH_GAIN = 800.0  # force per px of the tool's step into the square's face


def square_corners(centre: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(n, 8): the four corners of squares of side 2 HALF, first two along the square's own x axis."""
    local = np.array([[-HALF, -HALF], [HALF, -HALF], [HALF, HALF], [-HALF, HALF]])
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    x = centre[:, None, 0] + c * local[None, :, 0] - s * local[None, :, 1]
    y = centre[:, None, 1] + s * local[None, :, 0] + c * local[None, :, 1]
    return np.stack([x, y], -1).reshape(len(centre), 8)


def pushing_pairs(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A tool pushing a square of random pose in a 512 px workspace: the force is PUSH_GAIN times the
    tool's last step into the square's -y face (the side below its first two corners), while the tool
    is at that face; elsewhere 0. Where it is depends on the tool relative to the square, and how hard
    on how fast it moves, which one observation does not hold."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform(150, 362, (n, 2))
    angle = rng.uniform(-math.pi, math.pi, n)
    c, s = np.cos(angle), np.sin(angle)
    local = np.stack([rng.uniform(-1.5 * HALF, 1.5 * HALF, n), rng.uniform(-2.0 * HALF, -0.5 * HALF, n)], -1)
    tool = centre + np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]], -1)
    step_local = rng.uniform(-10, 10, (n, 2))
    step = np.stack([c * step_local[:, 0] - s * step_local[:, 1], s * step_local[:, 0] + c * step_local[:, 1]], -1)
    at_face = (np.abs(local[:, 0]) < HALF) & (local[:, 1] > -HALF - 15) & (local[:, 1] < -HALF + 5)
    force = PUSH_GAIN * np.clip(step_local[:, 1], 0, None) * at_face
    action = tool + rng.uniform(-10, 10, (n, 2))  # a command that does not tell the last step
    return {OBS_STATE: tool, PREVIOUS_STATE: tool - step, OBS_ENV_STATE: square_corners(centre, angle),
            "action": action, OBS_FORCE: force[:, None]}


def planar_policy(pairs, **overrides) -> RagDiffPolicy:
    stats = {k: {name: torch.tensor(getattr(np.asarray(v), name)(0), dtype=torch.float32)
                 for name in ("min", "max", "mean", "std")}
             for k, v in pairs.items() if k != PREVIOUS_STATE}
    config = make_config(**({"input_features": PLANAR, "output_features": ACTION_2D, "force_model": "contact",
                             "force_position_dims": [0, 1]} | overrides))
    torch.manual_seed(0)
    return RagDiffPolicy(config, dataset_stats=stats).eval()


def state_input(policy, pairs) -> torch.Tensor:
    s = policy.stats
    window = {OBS_STATE: torch.stack([s.normalize(torch.tensor(pairs[k], dtype=torch.float32), OBS_STATE)
                                      for k in (PREVIOUS_STATE, OBS_STATE)], dim=1),
              OBS_ENV_STATE: s.normalize(torch.tensor(pairs[OBS_ENV_STATE], dtype=torch.float32), OBS_ENV_STATE)[:, None]}
    return policy.forces.step_force_state(window)


def pushing_error(policy, pairs) -> float:
    """h_phi's mean absolute error (force) over the pairs that push, as the guardrail reads it."""
    force = step_force_predictions(policy, pairs)
    pushing = pairs[OBS_FORCE][:, 0] > 0
    return float(np.abs(force - pairs[OBS_FORCE][:, 0])[pushing].mean())


def test_the_objects_frame_and_the_displacement_let_h_phi_predict_a_push(tmp_path):
    train, held_out = pushing_pairs(n=20_000, seed=0), pushing_pairs(n=2000, seed=1)
    errors = {}
    for name, motion, frame in (("raw", False, None), ("frame", False, tuple(range(8))), ("both", True, tuple(range(8)))):
        policy = planar_policy(train)
        fit_step_force_head(policy, train, steps=4000, lr=2e-3, batch_size=128, progress=False, motion=motion,
                            frame_dims=frame)
        errors[name] = pushing_error(policy, held_out)
    mean_push = float(held_out[OBS_FORCE][held_out[OBS_FORCE] > 0].mean())
    # World positions leave the face's place to the MLP; without the displacement the push's speed is a guess.
    assert errors["both"] < 0.5 * errors["frame"] and errors["frame"] < errors["raw"]
    assert errors["both"] < 0.35 * mean_push < errors["raw"]
    # The settings are the checkpoint's: a reload predicts the same.
    policy.save_pretrained(tmp_path / "fitted")
    reloaded = RagDiffPolicy.from_pretrained(tmp_path / "fitted").eval()
    assert reloaded.config.step_force_motion and reloaded.config.step_force_frame_dims == tuple(range(8))
    assert pushing_error(reloaded, held_out) == pytest.approx(errors["both"], rel=1e-5)


def test_frame_inputs_do_not_change_when_the_scene_is_moved():
    pairs = pushing_pairs(n=50)
    policy = planar_policy(pairs, step_force_model=True, step_force_motion=True, step_force_frame_dims=tuple(range(8)))
    angle, shift = 0.7, np.array([23.0, -31.0])
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])

    def moved(x):  # rotated about the workspace centre, then shifted
        return ((x.reshape(len(x), -1, 2) - 256.0) @ rot.T + 256.0 + shift).reshape(x.shape)

    other = {k: (moved(v) if k != OBS_FORCE else v) for k, v in pairs.items()}

    def tool_inputs(p):
        action = policy.stats.normalize(torch.tensor(p["action"], dtype=torch.float32), "action")
        return policy.forces.step_force_inputs(state_input(policy, p), action)[2]

    here, there = tool_inputs(pairs), tool_inputs(other)
    assert here.shape == (50, 2 * (1 + 1 + 3))  # offset, displacement; both positions and the displacement in the frame
    torch.testing.assert_close(here[:, 4:], there[:, 4:], atol=1e-3, rtol=1e-4)  # the square's frame moved along
    assert not torch.allclose(here[:, :4], there[:, :4], atol=1e-2)  # world-frame inputs did not


def test_chunk_steps_read_the_commanded_positions_as_the_tool_and_its_previous_place():
    pairs = pushing_pairs(n=4)
    policy = planar_policy(pairs, step_force_model=True, step_force_motion=True, step_force_frame_dims=tuple(range(8)))
    seen = []

    class Spy(torch.nn.Module):
        def forward(self, state, action, tool):
            seen.append(tool)
            return tool[..., 0]

    policy.forces.step_force_head = Spy()
    state = state_input(policy, pairs)[:1, None]  # (1, 1, F): the current observation
    chunk = policy.stats.normalize(torch.tensor([[300.0, 200.0], [310.0, 200.0], [325.0, 204.0]]), "action")[None]
    policy.forces.chunk_step_force(state)(chunk)
    displacement = seen[0][0, :, 2:4] * 0.01  # back to normalised action units
    slope = policy.forces.action_unit_slope(chunk)
    x = lambda px: px * float(policy.stats.normalize(torch.tensor([1.0, 1.0]), "action")[0]
                              - policy.stats.normalize(torch.tensor([0.0, 0.0]), "action")[0])
    measured, before = pairs[OBS_STATE][0], pairs[PREVIOUS_STATE][0]
    assert float(displacement[0, 0]) == pytest.approx(x(measured[0] - before[0]), abs=1e-4)
    assert float(displacement[1, 0]) == pytest.approx(x(300.0 - measured[0]), abs=1e-4)  # to the first command
    assert float(displacement[2, 0]) == pytest.approx(x(10.0), abs=1e-4)  # between the first two commands
    assert slope > 0


def test_step_force_inputs_are_checked():
    pairs = pushing_pairs(n=20)
    with pytest.raises(ValueError, match="n_obs_steps >= 2"):
        planar_policy(pairs, step_force_motion=True, n_obs_steps=1, horizon=8)
    for bad in ([0, 1], [0, 1, 2], [0, 1, -2, 3], [0, 1, 2, True], "0,1,2,3"):
        with pytest.raises(ValueError, match="`step_force_frame_dims` must be non-negative"):
            planar_policy(pairs, step_force_frame_dims=bad)
    with pytest.raises(ValueError, match="two `force_position_dims`"):
        make_config(step_force_frame_dims=[0, 1, 2, 3], force_model="contact", force_position_dims=[0, 1, 2])
    with pytest.raises(ValueError, match="step_force_motion` must be true or false"):
        planar_policy(pairs, step_force_motion="yes")
    policy = planar_policy(pairs)
    with pytest.raises(ValueError, match="no step force model"):
        step_force_predictions(policy, pairs)
    with pytest.raises(ValueError, match=r"must index `observation.environment_state` \(dimension 8\)"):
        fit_step_force_head(policy, pairs, steps=1, progress=False, frame_dims=(0, 1, 8, 9))
    assert policy.config.step_force_frame_dims is None and policy.forces.step_force_head is None  # left as it was
    with pytest.raises(ValueError, match=f"no `{PREVIOUS_STATE}`"):
        fit_step_force_head(policy, {k: v for k, v in pairs.items() if k != PREVIOUS_STATE}, steps=1,
                            progress=False, motion=True)
    # Trained beside the denoiser, the displacement needs an observation before the state.
    trained = planar_policy(pairs, step_force_model=True, step_force_motion=True)
    batch = {OBS_STATE: torch.zeros(3, 2, 2), OBS_ENV_STATE: torch.zeros(3, 2, 8), OBS_FORCE: torch.zeros(3, 2, 1),
             "action": torch.zeros(3, 8, 2)}
    with pytest.raises(ValueError, match="needs n_obs_steps >= 3"):
        trained.forces.step_force_loss(batch)
    set_step_force_inputs(policy, True, (0, 1, 2, 3))
    assert policy.config.step_force_motion and policy.config.step_force_frame_dims == (0, 1, 2, 3)


def test_cli_flags_are_parsed_and_checked(tmp_path, capsys):
    cfg = cli.parse(fit_force.FitForceConfig, ["--policy.path=x", "--output_dir=y", "--rollouts=2", "--env.task=t",
                                                "--step_force_motion=true", "--step_force_frame_dims=[0, 1, 2, 3]"],
                    fit_force.PROG)
    assert cfg.step_force_motion is True and cfg.step_force_frame_dims == (0, 1, 2, 3) and cfg.env.task == "t"
    for flag, message in (("--step_force_motion=maybe", "step_force_motion"),
                          ("--step_force_frame_dims=[0,a]", "step_force_frame_dims"),
                          ("--step_force_frame_dims=0,1", "is now `--step_force_frame_dims=[0,1]`"),
                          ("--step_force_motion", "is now `--step_force_motion=true`")):
        with pytest.raises(SystemExit, match=re.escape(message)):
            fit_force.main(["--policy.path=x", "--output_dir=y", flag])
    pairs = pushing_pairs(n=20)
    planar_policy(pairs).save_pretrained(tmp_path / "ckpt")
    with pytest.raises(SystemExit, match="shape h_phi, which `--rollouts` fits"):
        fit_force.main([f"--policy.path={tmp_path / 'ckpt'}", f"--dataset.root={tmp_path}", "--step_force_motion=true",
                        f"--output_dir={tmp_path / 'out'}"])
