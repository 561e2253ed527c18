"""Fit a trained checkpoint's force models further: the contact model g_phi on its dataset's frames,
or the step force model h_phi on rollouts of the policy itself, through the policy's `ForceModels`.

Beside the denoiser, g_phi gets one update per training step, on the frames of one training batch,
which can leave it flatter in the commanded position than the contact it models. The slope matters
to the guardrail: its projection moves an action by the predicted excess over g_phi's gradient, so a
flat g_phi moves it too far. Only the force head's parameters change; the denoiser, the CG classifier
and what PrefMem keys were built from do not.

h_phi (`step_force_model`, the per-step guardrail's model) is fitted on (s_t, a_t, f_{t+1}) triples of
the policy's own episodes, its executed commands jittered so that the force's response to the command
is in the data: in demonstrations the commanded offset it reads carries the expert's own force
regulation, so a model fitted there does not predict the policy's executed actions.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import torch
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from .evaluation import run_episode
from .keys import OBS_FORCE
from .modeling_ragdiff import RagDiffPolicy

# The pairs' `observation.state` one step before each row's (the row's own at an episode's first step,
# as the policy's observation queue repeats it), for h_phi's `step_force_motion`.
PREVIOUS_STATE = "previous_observation.state"


def load_columns(root: Path, keys: tuple[str, ...] = (OBS_STATE, OBS_ENV_STATE, OBS_FORCE, "action",
                                                      "episode_index")) -> dict[str, np.ndarray]:
    """The named columns of a LeRobotDataset's frames (missing optional columns are left out)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    data = LeRobotDataset(root.name, root=root).hf_dataset.with_format("numpy")
    return {k: np.asarray(data[k], dtype=np.int64 if k == "episode_index" else np.float64)
            for k in keys if k in data.column_names}


def _frames(policy: RagDiffPolicy, columns: dict[str, np.ndarray],
            keys: list[str] | None = None) -> dict[str, torch.Tensor]:
    """Normalised (state, environment state, force) per frame, or only `keys` of them, checked against
    the policy's features."""
    needed = keys or [OBS_STATE, OBS_FORCE] + ([OBS_ENV_STATE] if policy.config.env_state_feature else [])
    out = {}
    for key in needed:
        if key not in columns:
            raise ValueError(f"The dataset has no `{key}` column, which this checkpoint's force model reads.")
        x = torch.as_tensor(np.asarray(columns[key], dtype=np.float32))
        if len(x) == 0:
            raise ValueError("The dataset has no frames to fit on.")
        x = x.reshape(len(x), -1)
        if x.shape[-1] != policy.config.input_features[key].shape[0]:
            raise ValueError(f"`{key}` has {x.shape[-1]} dimensions in the dataset but "
                             f"{policy.config.input_features[key].shape[0]} in the checkpoint.")
        if not torch.isfinite(x).all():
            raise ValueError(f"`{key}` holds NaN or infinite values in {int((~torch.isfinite(x)).any(-1).sum())} frames.")
        out[key] = policy.stats.normalize(x, key)
    return out


def fit_force_head(policy: RagDiffPolicy, columns: dict[str, np.ndarray], steps: int, lr: float = 1e-3,
                   batch_size: int = 64, seed: int = 0, progress: bool = True) -> dict[str, float]:
    """Train `policy`'s contact force head for `steps` updates on random batches of the frames in
    `columns` (the training loss, `ForceModels.force_loss`); the rest of the policy is frozen.
    Returns the mean squared error (normalised force) over all frames before and after."""
    from tqdm.auto import tqdm

    forces = policy.forces
    if forces.force_head is None:
        raise ValueError("This checkpoint has no force model (it was trained without `observation.force`).")
    if policy.config.force_model != "contact":
        raise ValueError(f"Only a contact force model can be fitted on single frames; this checkpoint's is "
                         f"{policy.config.force_model!r} (it pairs each action with the next frame's force).")
    _check_fit_args(steps, batch_size, lr)
    frames = _frames(policy, columns)
    n = len(frames[OBS_FORCE])

    def mse() -> float:
        with torch.no_grad():
            return float(forces.force_loss(frames))

    head = forces.force_head
    before = mse()
    optimizer = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=policy.config.optimizer_weight_decay)
    generator = torch.Generator().manual_seed(seed)
    head.train()
    for _ in tqdm(range(steps), desc="fitting g_phi", unit="step", disable=not progress, mininterval=2.0):
        idx = torch.randint(0, n, (batch_size,), generator=generator)
        loss = forces.force_loss({k: v[idx] for k, v in frames.items()})
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    head.eval()
    return {"mse_before": before, "mse_after": mse(), "frames": n}


def collect_step_pairs(runner, env, seeds, noise_std: float, seed: int = 0, progress: bool = True) -> dict:
    """Roll the policy of `runner` (an evaluation.PolicyRunner) out in `env` on `seeds`, adding
    N(0, `noise_std`) to the position dimensions of every executed action, and return per step the
    (physical) `observation.state`, the one before it (PREVIOUS_STATE), `observation.environment_state`,
    executed action and the force measured after it."""
    from tqdm.auto import tqdm

    if not (isinstance(noise_std, (int, float)) and not isinstance(noise_std, bool) and 0 <= noise_std < math.inf):
        raise ValueError(f"`noise_std` must be a finite number >= 0. Got {noise_std!r}.")
    policy = runner.policy
    if policy.config.force_position_dims is None:
        raise ValueError("Collecting step pairs needs `force_position_dims` (the tool position the actions command).")
    commanded = policy.forces.tool_dims
    rng = np.random.default_rng(seed)
    rows = {OBS_STATE: [], PREVIOUS_STATE: [], OBS_ENV_STATE: [], "action": [], OBS_FORCE: []}
    episode_start = 0

    def jitter_and_record(obs: dict, action: np.ndarray) -> np.ndarray:
        action = np.array(action, dtype=np.float64)
        action[commanded] += rng.normal(0.0, noise_std, len(commanded))
        state = np.asarray(obs["agent_pos"], dtype=np.float64)
        rows[PREVIOUS_STATE].append(rows[OBS_STATE][-1] if len(rows[OBS_STATE]) > episode_start else state)
        rows[OBS_STATE].append(state)
        rows[OBS_ENV_STATE].append(np.asarray(obs.get("environment_state", np.zeros(0)), dtype=np.float64))
        rows["action"].append(action)
        return action.astype(np.float32)

    for episode_seed in tqdm(list(seeds), desc="rollouts for h_phi", unit="episode", disable=not progress):
        # The env's per-step `force` is the one its next observation carries.
        episode_start = len(rows[OBS_STATE])
        result = run_episode(runner, env, int(episode_seed), act_hook=jitter_and_record)
        rows[OBS_FORCE].extend(np.array([f], dtype=np.float64) for f in result.forces)
    return {k: np.stack(v) for k, v in rows.items()}


def fit_step_force_head(policy: RagDiffPolicy, pairs: dict[str, np.ndarray], steps: int, lr: float = 1e-3,
                        batch_size: int = 64, seed: int = 0, progress: bool = True,
                        force_cap: float | None = None, motion: bool = False,
                        frame_dims: tuple[int, ...] | None = None) -> dict[str, float]:
    """Add the step force model h_phi to `policy` (a fresh one, `step_force_model=true`) and train it
    for `steps` updates on `pairs` (collect_step_pairs: each row's force is the one after its action),
    reading the tool's last displacement with `motion` and its positions in the frame of the keypoints
    `frame_dims` (the config's `step_force_motion`, `step_force_frame_dims`).
    With `force_cap`, forces above it are fitted as `force_cap`: h_phi is read against users' limits,
    and a few spikes orders of magnitude above them would otherwise dominate the squared error.
    h_phi predicts the force in units of `step_force_scale`, set here to `force_cap` (without one, the
    pairs' highest force), not in the policy's force normalisation, which may span far larger spikes.
    Returns the mean squared error (in those units) before and after, the number of pairs, the share
    of them capped and the scale."""
    from tqdm.auto import tqdm

    _check_fit_args(steps, batch_size, lr)
    if force_cap is not None and not (isinstance(force_cap, (int, float)) and not isinstance(force_cap, bool)
                                      and 0 < force_cap < math.inf):
        raise ValueError(f"`force_cap` must be a positive, finite force. Got {force_cap!r}.")
    if policy.config.force_position_dims is None:
        raise ValueError("h_phi reads the commanded tool offset: the checkpoint needs `force_position_dims`.")
    if OBS_FORCE not in policy.config.input_features:
        raise ValueError("This checkpoint has no `observation.force` feature to fit h_phi on.")
    if motion and PREVIOUS_STATE not in pairs:
        raise ValueError(_NO_PREVIOUS_STATE)
    set_step_force_inputs(policy, motion, frame_dims)
    capped = 0.0
    if force_cap is not None and OBS_FORCE in pairs:
        force = np.asarray(pairs[OBS_FORCE], dtype=np.float64)
        over = np.isfinite(force) & (force > force_cap)  # NaN and inf stay, for _frames to refuse
        capped = float(over.mean()) if force.size else 0.0
        pairs = dict(pairs, **{OBS_FORCE: np.where(over, force_cap, force)})
    frames = _frames(policy, pairs)
    action = torch.as_tensor(np.asarray(pairs["action"], dtype=np.float32))
    if action.ndim != 2 or action.shape[-1] != policy.config.action_feature.shape[0] or len(action) != len(frames[OBS_FORCE]):
        raise ValueError(f"`action` must be one action of {policy.config.action_feature.shape[0]} dimensions per pair; "
                         f"got shape {tuple(action.shape)} for {len(frames[OBS_FORCE])} pairs.")
    if not torch.isfinite(action).all():
        raise ValueError("`action` holds NaN or infinite values.")
    state = _step_force_state_of_pairs(policy, pairs, frames)
    inputs = (state, policy.stats.normalize(action, ACTION))
    force = np.asarray(pairs[OBS_FORCE], dtype=np.float64)
    policy.config.step_force_scale = float(force_cap if force_cap is not None else max(force.max(), 1e-6))
    forces = policy.forces
    target = forces.step_force_target(frames[OBS_FORCE]).reshape(-1)
    policy.config.step_force_model = True
    forces.step_force_head = head = forces.make_step_force_head()

    def loss_of(idx=None) -> torch.Tensor:
        s, a = (inputs[0], inputs[1]) if idx is None else (inputs[0][idx], inputs[1][idx])
        pred = head(*forces.step_force_inputs(s, a))
        return torch.nn.functional.mse_loss(pred, target if idx is None else target[idx])

    with torch.no_grad():
        before = float(loss_of())
    optimizer = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=policy.config.optimizer_weight_decay)
    generator = torch.Generator().manual_seed(seed)
    head.train()
    for _ in tqdm(range(steps), desc="fitting h_phi", unit="step", disable=not progress, mininterval=2.0):
        loss = loss_of(torch.randint(0, len(target), (batch_size,), generator=generator))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    head.eval()
    with torch.no_grad():
        after = float(loss_of())
    return {"mse_before": before, "mse_after": after, "frames": len(target), "capped": capped,
            "scale": policy.config.step_force_scale}


_NO_PREVIOUS_STATE = (f"h_phi with `step_force_motion` reads each pair's previous state: the pairs have no "
                      f"`{PREVIOUS_STATE}` (collect them with collect_step_pairs).")


def _step_force_state_of_pairs(policy: RagDiffPolicy, pairs: dict, frames: dict[str, torch.Tensor]) -> torch.Tensor:
    """h_phi's state input (`ForceModels.step_force_state`) per pair, from its normalised `frames`."""
    window = {k: v[:, None] for k, v in frames.items()}
    if policy.config.step_force_motion:
        if PREVIOUS_STATE not in pairs:
            raise ValueError(_NO_PREVIOUS_STATE)
        previous = _frames(policy, {OBS_STATE: pairs[PREVIOUS_STATE]}, keys=[OBS_STATE])[OBS_STATE]
        window[OBS_STATE] = torch.stack([previous, frames[OBS_STATE]], dim=1)
    return policy.forces.step_force_state(window)


def step_force_predictions(policy: RagDiffPolicy, pairs: dict[str, np.ndarray]) -> np.ndarray:
    """`policy`'s h_phi prediction (physical force) after each pair's action (collect_step_pairs), as
    replanning and the per-step guardrail read it."""
    if policy.forces.step_force_head is None:
        raise ValueError("This checkpoint has no step force model h_phi.")
    frames = _frames(policy, pairs)
    action = policy.stats.normalize(torch.as_tensor(np.asarray(pairs["action"], dtype=np.float32)), ACTION)
    with torch.no_grad():
        return policy.forces.step_force(_step_force_state_of_pairs(policy, pairs, frames))(action).numpy()


def set_step_force_inputs(policy: RagDiffPolicy, motion: bool, frame_dims: tuple[int, ...] | None) -> None:
    """Set what h_phi reads besides state and action on `policy`'s config (`step_force_motion`,
    `step_force_frame_dims`), checked against its features; where that is invalid the config is left
    as it was."""
    config = policy.config
    before = (config.step_force_motion, config.step_force_frame_dims)
    config.step_force_motion, config.step_force_frame_dims = motion, frame_dims
    try:
        config.validate_step_force_inputs()
        if config.force_position_dims is not None:
            policy.forces.step_force_tool_dim()  # checks the dimensions against the features
    except ValueError:
        config.step_force_motion, config.step_force_frame_dims = before
        raise


def _check_fit_args(steps, batch_size, lr) -> None:
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"`steps` must be a positive integer. Got {steps!r}.")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"`batch_size` must be a positive integer. Got {batch_size!r}.")
    if not (isinstance(lr, (int, float)) and not isinstance(lr, bool) and 0 < lr < math.inf):
        raise ValueError(f"`lr` must be a positive, finite number. Got {lr!r}.")


def check_output_dir(source: Path, output_dir: Path) -> None:
    """The fitted checkpoint goes beside `source`, never over or inside it."""
    source, output_dir = Path(source).resolve(), Path(output_dir).resolve()
    if output_dir == source:
        raise ValueError(f"`output_dir` must differ from the checkpoint ({source}), which is kept as it is.")
    if source in output_dir.parents:
        raise ValueError(f"`output_dir` must not lie inside the checkpoint ({source}): it would be copied into itself.")


def save_fitted(policy: RagDiffPolicy, source: Path, output_dir: Path) -> Path:
    """Write `policy` as a new pretrained_model folder: `source`'s other files (processors, train
    config) copied, the weights replaced. `source` itself is never overwritten."""
    check_output_dir(source, output_dir)
    source, output_dir = Path(source), Path(output_dir)
    shutil.copytree(source, output_dir, dirs_exist_ok=True)
    policy.save_pretrained(output_dir)
    return output_dir
