"""RAG-Diff policy: a transformer diffusion policy whose denoiser cross-attends to observation tokens.

The denoiser follows Chi et al.'s transformer variant of Diffusion Policy with one change the method
needs: the diffusion-step embedding is added to the action tokens instead of being a memory token, so
the cross-attention memory (context tokens C, optionally with retrieved prompt tokens P) does not depend
on the denoising step and its keys/values are computed once per action chunk (`memory_kv`).
"""

import dataclasses
import math
from collections import deque

import einops
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lerobot.policies.diffusion.modeling_diffusion import (
    DiffusionRgbEncoder,
    DiffusionSinusoidalPosEmb,
    _make_noise_scheduler,
)
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE
from lerobot.utils.import_utils import require_package

from .configuration_ragdiff import VALUE_TERMS, RagDiffConfig
from .constraints import avoid_sdf, preference_cost
from .heads import ConstraintClassifier, ContactForceModel, ForcePredictor, StepForceModel
from .ema import WeightAverage
from .memory.encoders import PolicyEncoder
from .normalization import PolicyStatistics
from .preference_codecs import decode_batch
from .preferences import Preference
from .sampling import MODE_TERMS, ChunkGuidance, input_gradient, sample_actions

OBS_FORCE = "observation.force"
OBS_PREFERENCE = "observation.preference"

# Cached cross-attention keys/values: one (K, V) pair per decoder block, each (B, heads, T_mem, d_head).
MemoryKV = list[tuple[Tensor, Tensor]]


class RagDiffPolicy(PreTrainedPolicy):
    """Transformer diffusion policy steered at inference by retrieval-augmented guidance (RAG-Diff).

    The denoiser is frozen at inference; `config.sampler` picks how it is steered (see sampling.py).
    The steering inputs are, per action chunk: the entries PrefMem retrieves for the observation window
    (their snippets become I-Atten prompt tokens, their preference parameterises value guidance) and
    any preference the user states (`observation.preference` with the stated flag, or
    `update_preference`), which takes priority and is written to the memory by the δ rule.
    """

    config_class = RagDiffConfig
    name = "ragdiff"

    def __init__(self, config: RagDiffConfig, dataset_stats: dict | None = None, **kwargs):
        require_package("diffusers", extra="diffusion")
        super().__init__(config)
        self.config = config
        if config.base_policy_path:
            from .wrapping import load_diffusion_base

            self.model, dataset_stats = load_diffusion_base(config, dataset_stats)
        else:
            config.validate_features()
            self.model = RagDiffModel(config)
        self.ema_model = (WeightAverage(self.model, config.ema_power, config.ema_max_decay, shared=(config,))
                          if config.use_ema else None)
        features = {**config.input_features, **config.output_features}
        self.stats = PolicyStatistics(features, config.normalization_mapping, dataset_stats)
        force_ft = config.input_features.get(OBS_FORCE)
        self.force_head = None
        if config.force_head and force_ft is not None:
            self.force_head = self._make_force_head()
        self.step_force_head = None
        if config.step_force_model:
            if force_ft is None:
                raise ValueError("`step_force_model` needs `observation.force` among the input features.")
            self.step_force_head = self._make_step_force_head()
        self.cg_classifier = None
        if config.guidance.train_constraint is not None:
            self.cg_classifier = ConstraintClassifier(config.horizon, config.action_feature.shape[0],
                                                      self.model.context_dim, config.aux_hidden_dim)
        self._memory = None
        self._encoders = None
        self.reset()

    # --- LeRobot policy interface ----------------------------------------------------------------------
    def get_optim_params(self) -> dict:
        params = [p for p in self.parameters() if p.requires_grad]
        heads = {id(p) for head in (self.force_head, self.step_force_head, self.cg_classifier) if head is not None
                 for p in head.parameters()}
        if self.config.aux_lr is None or not heads:
            return params
        return [{"params": [p for p in params if id(p) not in heads]},
                {"params": [p for p in params if id(p) in heads], "lr": self.config.aux_lr}]

    def update(self) -> None:
        """Called by `lerobot-train` after every optimiser step: fold the new weights into the average."""
        if self.ema_model is not None:
            self.ema_model.update_parameters(self.model)

    @property
    def inference_model(self) -> nn.Module:
        """The base that samples and tokenises at inference: the weight average in eval mode once it
        holds an update (`use_ema`), else the trained weights (training, no average kept, or `use_ema`
        set to false after loading, to evaluate a checkpoint's trained weights)."""
        if (self.ema_model is None or not self.config.use_ema or self.training
                or int(self.ema_model.n_averaged) == 0):
            return self.model
        return self.ema_model.module

    def reset(self):
        """Clear observation and action queues and the episode's stated preferences. Call on `env.reset()`."""
        self._queues = {
            OBS_STATE: deque(maxlen=self.config.n_obs_steps),
            ACTION: deque(maxlen=self.config.n_action_steps),
        }
        if self.config.image_features:
            self._queues[OBS_IMAGES] = deque(maxlen=self.config.n_obs_steps)
        if self.config.env_state_feature:
            self._queues[OBS_ENV_STATE] = deque(maxlen=self.config.n_obs_steps)
        self._stated: dict[int, Preference] = {}
        self._goals_until_done: list[tuple[int, int]] = []  # (sample, choice_done dim) the chunk guides to
        self._guiding_force_limits: list[tuple[int, float]] = []  # (sample, limit) the chunk was guided by
        self._step_guard_limits: list[tuple[int, float]] = []  # (sample, limit) each executed action keeps
        self._last_chunk: Tensor | None = None
        self.last_retrieval: dict | None = None

    def _stack_images(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        if not self.config.image_features:
            return batch
        batch = dict(batch)  # shallow copy: adding a key must not modify the caller's dict
        batch[OBS_IMAGES] = torch.stack([batch[key] for key in self.config.image_features], dim=-4)
        return batch

    def _queued_window(self) -> dict[str, Tensor]:
        """The observation window held in the queues, (B, n_obs_steps, ...) per key."""
        return {k: torch.stack(list(self._queues[k]), dim=1) for k in self._queues if k != ACTION and self._queues[k]}

    def _window(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        if any(len(q) > 0 for q in self._queues.values()):
            return self._queued_window()
        batch = dict(batch)
        for key in self.config.image_features:
            if batch[key].ndim == 4:
                batch[key] = batch[key].unsqueeze(1)
        return self._stack_images(batch)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """Predict `n_action_steps` actions from the observation window, steered by `config.sampler`.

        Online (queues populated by `select_action`) the window comes from the queues; offline (e.g. a
        dataloader batch with a time dimension) the batch is used directly.
        """
        window = self._window(batch)
        tasks = batch.get("task")
        model = self.inference_model
        context = model.context_tokens(window)  # once per chunk: retrieval key, CG and sampler share it
        guidance = self.chunk_guidance(window, tasks, context)
        chunk = model.sample_chunk(window, guidance, self.config.sampler, noise=noise, context=context)
        self._last_chunk = chunk
        start = self.config.n_obs_steps - 1
        return chunk[:, start : start + self.config.n_action_steps]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """Return the next action, replanning a chunk when the action queue is empty.

        Same queue semantics as LeRobot's diffusion policy: `n_obs_steps` observations are cached (the
        first one is repeated to fill the window), a `horizon`-long chunk is generated and its
        `n_action_steps` actions starting at the current step are executed. A preference stated in
        `observation.preference` is applied (and remembered) before the next chunk.
        """
        batch = {k: v for k, v in batch.items() if k != ACTION}
        batch = self._stack_images(batch)
        self._queues = populate_queues(self._queues, batch)
        if OBS_PREFERENCE in batch and self.config.sampler != "dp":
            if self._observe_stated(batch[OBS_PREFERENCE]):
                self._queues[ACTION].clear()  # a new statement: replan now, do not finish the old chunk
        if self._queues[ACTION] and self._guided_goal_reached(batch):
            self._queues[ACTION].clear()  # e.g. the drink is held: its goal would pull the rest of the chunk back
        # h_phi's input this step, built only where a force check reads it (not in dp mode, say).
        reads_state = self._step_guard_limits or (self._guiding_force_limits
                                                  and self.config.guidance.replan_on_predicted_force)
        state = self._step_force_state(self._queued_window()) if reads_state else None
        if self._queues[ACTION] and self._guiding_force_limit_exceeded(batch, state):
            self._queues[ACTION].clear()  # the plan did not keep the limit: plan again from here
        if len(self._queues[ACTION]) == 0:
            if self._stated and self.config.sampler != "dp":
                self.remember_stated()
            actions = self.predict_action_chunk(batch, noise=noise)
            self._queues[ACTION].extend(actions.transpose(0, 1))
        action = self._queues[ACTION].popleft()
        if self._step_guard_limits:  # a chunk planned just now may have set them
            action = self._step_guard(action, state if state is not None
                                      else self._step_force_state(self._queued_window()))
        return action

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Training loss: the diffusion loss plus the auxiliary heads' losses (on detached inputs)."""
        batch = dict(batch)
        for key in self.config.image_features:
            if self.config.n_obs_steps == 1 and batch[key].ndim == 4:
                batch[key] = batch[key].unsqueeze(1)
        batch = self._stack_images(batch)
        loss, context = self.model.compute_loss(batch, return_context=True)
        info = {"diffusion_loss": loss.item()}
        total = loss
        if self.force_head is not None and OBS_FORCE in batch:
            force_loss = self._force_loss(batch)
            total = total + self.config.aux_loss_weight * force_loss
            info["force_loss"] = force_loss.item()
        if self.step_force_head is not None and OBS_FORCE in batch:
            step_loss = self._step_force_loss(batch)
            total = total + self.config.aux_loss_weight * step_loss
            info["step_force_loss"] = step_loss.item()
        if self.cg_classifier is not None:
            cg_loss = self._classifier_loss(batch, context.detach())
            total = total + self.config.aux_loss_weight * cg_loss
            info["cg_loss"] = cg_loss.item()
        return total, info

    # --- auxiliary heads --------------------------------------------------------------------------------
    def _make_force_head(self) -> nn.Module:
        cfg = self.config
        action_dim = cfg.action_feature.shape[0]
        if cfg.force_model == "transition":
            return ForcePredictor(self._state_feature_dim(), action_dim, cfg.aux_hidden_dim)
        dims = self._check_tool_dims()
        env_dim = cfg.env_state_feature.shape[0] if cfg.env_state_feature else 0
        anchors = cfg.force_anchor_dims
        if anchors:
            if max(anchors) >= env_dim:
                raise ValueError(f"`force_anchor_dims` {list(anchors)} must index `observation.environment_state` "
                                 f"(dimension {env_dim}).")
            return ContactForceModel(len(anchors), 0, cfg.aux_hidden_dim)  # one relative position per point
        return ContactForceModel(len(dims), env_dim, cfg.aux_hidden_dim)

    def _make_step_force_head(self) -> StepForceModel:
        cfg = self.config
        return StepForceModel(self._state_feature_dim(), cfg.action_feature.shape[0], self._step_force_tool_dim(),
                              cfg.aux_hidden_dim)

    def _step_force_tool_dim(self) -> int:
        """The number of h_phi's tool inputs (`_step_force_inputs`), its settings checked against the features."""
        cfg = self.config
        n = len(self._check_tool_dims())
        points = cfg.step_force_frame_dims
        if points:
            env_dim = cfg.env_state_feature.shape[0] if cfg.env_state_feature else 0
            if max(points) >= env_dim:
                raise ValueError(f"`step_force_frame_dims` {list(points)} must index `observation.environment_state` "
                                 f"(dimension {env_dim}).")
        # The commanded offset; the last displacement; the measured and commanded positions in the
        # object's frame, and the displacement there.
        return n * (1 + cfg.step_force_motion + (2 + cfg.step_force_motion) * bool(points))

    def _check_tool_dims(self) -> list[int]:
        """`force_position_dims`, checked against the state and the action dimensions commanding them."""
        cfg = self.config
        action_dim = cfg.action_feature.shape[0]
        dims, state_dim = list(cfg.force_position_dims), cfg.robot_state_feature.shape[0]
        if max(dims) >= state_dim or len(dims) > action_dim:
            raise ValueError(
                f"`force_position_dims` {dims} must index `observation.state` (dimension {state_dim}) and "
                f"name at most one state dimension per action dimension (the action has {action_dim}).")
        commanded = cfg.guidance.position_dims
        if commanded is not None and (len(commanded) != len(dims) or max(commanded) >= action_dim):
            raise ValueError(
                f"`guidance.position_dims` {list(commanded)} name the action dimensions that command the "
                f"tool position `force_position_dims` {dims}: one per state dimension, within the action's "
                f"{action_dim}.")
        return dims

    def _contact_inputs(self, state: Tensor, env: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """The contact model's inputs from the normalised robot state (its tool position possibly a
        commanded one) and environment state: the tool position and the environment state, or with
        `force_anchor_dims` the tool position relative to each scene point, in the state's
        normalisation (it is affine per dimension, so norm(x) - norm(a) is (x - a) scaled)."""
        dims = list(self.config.force_position_dims)
        position = state[..., dims]
        anchors = self.config.force_anchor_dims
        if not anchors:
            return position, env
        points = self.stats.unnormalize(env, OBS_ENV_STATE).expand(*state.shape[:-1], env.shape[-1])
        relative = []
        for start in range(0, len(anchors), len(dims)):
            # A state holding the point where the tool position goes; its other dimensions are unread.
            at_point = torch.zeros_like(state)
            at_point[..., dims] = points[..., list(anchors[start:start + len(dims)])]
            relative.append(position - self.stats.normalize(at_point, OBS_STATE)[..., dims])
        return torch.cat(relative, dim=-1), None

    def _force_loss(self, batch: dict[str, Tensor]) -> Tensor:
        measured = batch[OBS_FORCE].detach()
        if self.config.force_model == "contact":
            # Every observation step: the force measured with the tool where it was.
            env = batch[OBS_ENV_STATE].detach() if self.config.env_state_feature else None
            pred = self.force_head(*self._contact_inputs(batch[OBS_STATE].detach(), env))
            return F.mse_loss(pred, measured.reshape(pred.shape))
        # Pair (s_t, a_t) with the force measured at the next observation.
        nxt = min(1, self.config.n_obs_steps - 1)
        pred = self.force_head(self._state_features(batch, step=0).detach(), batch[ACTION][:, 0].detach())
        return F.mse_loss(pred, measured[:, nxt].reshape(pred.shape))

    def _step_force_state(self, window: dict[str, Tensor], step: int = -1) -> Tensor:
        """h_phi's state input from a normalised window (B, T, ...): the state features of observation
        `step` and, with `step_force_motion`, the tool position (normalised state) one observation before
        (at the window's first step the same one: the queue repeats an episode's first observation)."""
        state = self._state_features(window, step)
        if not self.config.step_force_motion:
            return state
        robot = window[OBS_STATE]
        at = step % robot.shape[1]
        return torch.cat([state, robot[:, max(at - 1, 0), list(self.config.force_position_dims)]], dim=-1)

    def _in_action_units(self, tool: Tensor, action: Tensor) -> Tensor:
        """A physical tool position (..., P) in the action's normalisation, at the dimensions commanding
        it: written into a detached copy of the normalised `action` (..., A)."""
        commanded = self._position_dims(len(self.config.force_position_dims))
        at_tool = self.stats.unnormalize(action.detach(), ACTION).clone()
        at_tool[..., commanded] = tool
        return self.stats.normalize(at_tool, ACTION)[..., commanded]

    def _step_force_inputs(self, state: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """h_phi's inputs from its state input (`_step_force_state`, (..., F)) and normalised actions
        (..., A): the state features, the action and the tool inputs. Those are the commanded tool offset
        (commanded minus measured position, in the action's normalisation) and, as configured, the last
        displacement (measured now minus one observation before) and both positions and the
        displacement in the pushed object's frame (`step_force_frame_dims`)."""
        cfg = self.config
        dims, n_state, n_feat = list(cfg.force_position_dims), cfg.robot_state_feature.shape[0], self._state_feature_dim()
        commanded = self._position_dims(len(dims))

        def tool_position(normalised_robot: Tensor) -> Tensor:  # physical units
            return self.stats.unnormalize(normalised_robot, OBS_STATE)[..., dims]

        robot = state[..., :n_state]
        tool = tool_position(robot)
        tool_commanded = self._in_action_units(tool, action)
        inputs = [(action[..., commanded] - tool_commanded) / StepForceModel.OFFSET_SCALE]
        if cfg.step_force_motion:
            before = robot.clone()
            before[..., dims] = state[..., n_feat:]
            tool_before = tool_position(before)
            displacement = tool - tool_before
            inputs.append((tool_commanded - self._in_action_units(tool_before, action)) / StepForceModel.OFFSET_SCALE)
        if cfg.step_force_frame_dims:
            env = self.stats.unnormalize(state[..., n_state:n_feat], OBS_ENV_STATE)
            points = env[..., list(cfg.step_force_frame_dims)].unflatten(-1, (-1, 2))
            origin, axis = points.mean(-2), points[..., 1, :] - points[..., 0, :]
            axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-9)

            def in_frame(v: Tensor) -> Tensor:  # rotated into the object's (x, y), scaled isotropically
                return torch.stack([(v * axis).sum(-1), v[..., 1] * axis[..., 0] - v[..., 0] * axis[..., 1]],
                                   dim=-1) * slope

            slope = self._action_unit_slope(action)
            target = self.stats.unnormalize(action, ACTION)[..., commanded]
            inputs += [in_frame(tool - origin) / StepForceModel.FRAME_SCALE,
                       in_frame(target - origin) / StepForceModel.FRAME_SCALE]
            if cfg.step_force_motion:
                inputs.append(in_frame(displacement) / StepForceModel.OFFSET_SCALE)
        shape = action.shape[:-1]
        return state[..., :n_feat], action, torch.cat([x.expand(*shape, x.shape[-1]) for x in inputs], dim=-1)

    def _action_unit_slope(self, like: Tensor) -> Tensor:
        """Normalised action units per physical unit, averaged over the dimensions commanding the tool:
        one scale for both axes, so that positions rotated into an object's frame keep their lengths."""
        commanded = self._position_dims(len(self.config.force_position_dims))
        one = like.new_zeros(self.config.action_feature.shape[0])
        one[commanded] = 1.0
        return (self.stats.normalize(one, ACTION) - self.stats.normalize(torch.zeros_like(one), ACTION))[commanded].mean()

    def _step_force_loss(self, batch: dict[str, Tensor]) -> Tensor:
        """h_phi on (s_t, a_t) pairs against the force measured at the next observation (with
        `step_force_motion`, s_t is the window's second observation, whose displacement the first gives)."""
        step = int(self.config.step_force_motion)
        if self.config.step_force_motion and self.config.n_obs_steps < 3:
            raise ValueError("Training h_phi with `step_force_motion` beside the denoiser needs n_obs_steps >= 3 "
                             "(a step before the state and one after); fit it on rollouts instead "
                             "(`lerobot-ragdiff-fit-force --rollouts=N`).")
        nxt = min(step + 1, self.config.n_obs_steps - 1)
        inputs = self._step_force_inputs(self._step_force_state(batch, step=step).detach(),
                                         batch[ACTION][:, step].detach())
        pred = self.step_force_head(*inputs)
        return F.mse_loss(pred, self.step_force_target(batch[OBS_FORCE][:, nxt].detach()).reshape(pred.shape))

    def step_force_target(self, force: Tensor) -> Tensor:
        """h_phi's target for a normalised `observation.force` (..., 1): the force in units of
        `step_force_scale`, or as it is without one."""
        scale = self.config.step_force_scale
        return force if scale is None else self.stats.unnormalize(force, OBS_FORCE) / scale

    def _step_force_in_physical_units(self, predicted):
        """h_phi's prediction (...) as a force in physical units (...): times `step_force_scale`."""
        scale = self.config.step_force_scale
        return self._in_physical_units(predicted) if scale is None else (lambda x: predicted(x) * scale)

    def _step_force_fn(self, state: Tensor):
        """h_phi as the replan check and the per-step guardrail use it: normalised actions (..., A) ->
        predicted force in physical units (...), given h_phi's state input (`_step_force_state`, (..., F))."""
        return self._step_force_in_physical_units(
            lambda action: self.step_force_head(*self._step_force_inputs(state, action)))

    def _in_physical_units(self, normalised):
        """A force model's normalised prediction (...) as a force in physical units (...)."""
        return lambda x: self.stats.unnormalize(normalised(x).unsqueeze(-1), OBS_FORCE).squeeze(-1)

    def _step_guard(self, action: Tensor, state: Tensor) -> Tensor:
        """The per-step guardrail (`guidance.guard_each_step`): each sample's normalised action (B, A)
        projected under its limit by h_phi, given h_phi's current state input (B, F)."""
        out = action.clone()
        for i, limit in self._step_guard_limits:
            if i < len(action):
                force = self._step_force_fn(state[i : i + 1])
                out[i : i + 1] = self._project_under_limit(force, action[i : i + 1], limit)
        return out

    def _project_under_limit(self, force, a_norm: Tensor, limit: float) -> Tensor:
        """Newton steps on a force model until it predicts `guard_force_fraction` x `limit` or less, each
        at most `guard_max_step` long (the model is learned: where it is flat a full step leaves the data)."""
        g = self.config.guidance
        limit = limit * g.guard_force_fraction
        for _ in range(g.guard_iters):
            excess = torch.clamp(force(a_norm) - limit, min=0.0)
            if not (excess > 0).any():
                break
            grad = input_gradient(force, a_norm)
            step = excess[..., None] * grad / grad.pow(2).sum(-1, keepdim=True).clamp_min(1e-12)
            length = step.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            a_norm = a_norm - step * (g.guard_max_step / length).clamp(max=1.0)
        return a_norm

    def _force_fn(self, state: Tensor):
        """g_phi as the value functions use it: normalised chunk (B, T, A) -> predicted force in
        physical units (B, T), given the normalised state features (B, 1, F) of the chunk's context."""
        if self.config.force_model == "transition":
            def normalised(x: Tensor) -> Tensor:
                return self.force_head(state, x)
        else:
            dims, n_state = list(self.config.force_position_dims), self.config.robot_state_feature.shape[0]
            env = state[..., n_state:] if self.config.env_state_feature else None
            current = self.stats.unnormalize(state[..., :n_state], OBS_STATE)
            commanded = self._position_dims(len(dims))

            def normalised(x: Tensor) -> Tensor:
                # The tool tracks its targets, so step tau's force is the force at the commanded
                # position, written in the state's own normalisation.
                s = current.expand(*x.shape[:-1], n_state).clone()
                s[..., dims] = self.stats.unnormalize(x, ACTION)[..., commanded]
                return self.force_head(*self._contact_inputs(self.stats.normalize(s, OBS_STATE), env))

        return self._in_physical_units(normalised)

    def _step_force_chunk_fn(self, state: Tensor):
        """h_phi over a chunk (`guidance.value_force_model="h_phi"`): normalised chunk (B, T, A) ->
        predicted force in physical units (B, T), given h_phi's state input (`_step_force_state`,
        (B, 1, F)) at the current observation. Step 0 reads the measured tool position; step tau the
        commanded position of step tau-1, which the tool tracks (and with `step_force_motion` the one
        before as its previous position); the rest of the state stays the current one."""
        dims, n_state = list(self.config.force_position_dims), self.config.robot_state_feature.shape[0]
        n_feat = self._state_feature_dim()
        commanded = self._position_dims(len(dims))

        def normalised(x: Tensor) -> Tensor:
            s = state.expand(*x.shape[:-1], state.shape[-1])
            robot = self.stats.unnormalize(s[..., :n_state], OBS_STATE).clone()
            robot[:, 1:, dims] = self.stats.unnormalize(x[:, :-1], ACTION)[..., commanded]
            robot = self.stats.normalize(robot, OBS_STATE)
            parts = [robot, s[..., n_state:n_feat]]
            if self.config.step_force_motion:
                parts.append(torch.cat([s[:, :1, n_feat:], robot[:, :-1, dims]], dim=1))
            return self.step_force_head(*self._step_force_inputs(torch.cat(parts, dim=-1), x))

        return self._step_force_in_physical_units(normalised)

    def _state_feature_dim(self) -> int:
        dim = self.config.robot_state_feature.shape[0]
        if self.config.env_state_feature:
            dim += self.config.env_state_feature.shape[0]
        return dim

    def _state_features(self, window: dict[str, Tensor], step: int = -1) -> Tensor:
        """Normalised state (+ environment state) of one observation step: the force head's s."""
        feats = [window[OBS_STATE][:, step]]
        if self.config.env_state_feature:
            feats.append(window[OBS_ENV_STATE][:, step])
        return torch.cat(feats, dim=-1)

    def _classifier_loss(self, batch: dict[str, Tensor], context: Tensor) -> Tensor:
        """c_psi learns the training-time constraint's cost of the clean chunk from its noisy version."""
        clean = batch[ACTION].detach()
        with torch.no_grad():
            state = self._state_features(batch, step=-1)
            step_state = self._step_force_state(batch) if self.step_force_head is not None else None
            labels = self._cost_fn([Preference.parse(self.config.guidance.train_constraint)] * clean.shape[0],
                                   state, step_state=step_state)(clean)
        scheduler = self.model.noise_scheduler
        t = torch.randint(0, scheduler.config.num_train_timesteps, (clean.shape[0],), device=clean.device)
        noisy = scheduler.add_noise(clean, torch.randn_like(clean), t)
        # Huber, not MSE: early log-costs are large, and LeRobot clips the gradient norm of all
        # parameters together, so an unbounded classifier gradient would shrink the denoiser's steps.
        return F.smooth_l1_loss(self.cg_classifier(noisy, t, context), torch.log1p(labels))

    # --- guidance inputs for one chunk -------------------------------------------------------------------
    @property
    def memory(self):
        """The attached PrefMem (loaded from `config.memory.path` / `repo_id` on first use), or None."""
        if self._memory is None and self.config.memory.source:
            from .memory.store import PrefMem

            self.attach_memory(PrefMem.from_pretrained(
                self.config.memory.source, revision=self.config.memory.revision,
                index_kind=self.config.memory.index, faiss_min_entries=self.config.memory.faiss_min_entries))
        return self._memory

    def attach_memory(self, memory) -> None:
        from .memory.encoders import make_text_encoder, make_window_encoder

        window_encoder = make_window_encoder(self.config.memory, self)
        shapes = {k: ft.shape for k, ft in self.config.input_features.items()
                  if k in (OBS_STATE, OBS_ENV_STATE) or k in self.config.image_features}
        shapes[ACTION] = self.config.action_feature.shape
        memory.check_compatible(window_encoder.name, window_encoder.fingerprint, shapes)
        self._memory = memory
        previous = self._encoders[1] if self._encoders is not None else None
        self._encoders = (window_encoder, make_text_encoder(self.config.memory, window_encoder, previous))

    def _raw_window(self, window: dict[str, Tensor]) -> dict[str, Tensor]:
        """Normalised window (as the model sees it) -> physical units (as the memory stores it)."""
        raw = {k: self.stats.unnormalize(window[k], k) for k in (OBS_STATE, OBS_ENV_STATE) if k in window}
        for i, key in enumerate(self.config.image_features):
            raw[key] = self.stats.unnormalize(window[OBS_IMAGES][:, :, i], key)
        return raw

    def context_tokens_from_raw(self, raw: dict[str, Tensor]) -> Tensor:
        """Context tokens of physical-unit windows {key: (B, T_o, ...)} (memory snippets, queries)."""
        device = next(self.parameters()).device
        window = {k: self.stats.normalize(raw[k].to(device).float(), k) for k in (OBS_STATE, OBS_ENV_STATE) if k in raw}
        if self.config.image_features:
            images = []
            for key in self.config.image_features:
                img = raw[key].to(device)
                if img.dtype == torch.uint8:
                    img = img.float() / 255.0
                    if img.shape[-1] == 3:  # stored HWC
                        img = img.movedim(-1, -3)
                images.append(self.stats.normalize(img, key))
            window[OBS_IMAGES] = torch.stack(images, dim=2)
        return self.inference_model.context_tokens(window)

    def prompt_tokens(self, snippet: dict[str, Tensor]) -> Tensor:
        """I-Atten prompt tokens P from retrieved snippets {key: (B, N, T, ...)}: the snippets' windows
        through the base's own observation tokenizer, their actions through its action embedding."""
        b, n = snippet[ACTION].shape[:2]
        flat = {k: v.flatten(0, 1) for k, v in snippet.items()}
        obs_tokens = self.context_tokens_from_raw(flat)
        actions = self.stats.normalize(flat[ACTION].to(obs_tokens.device).float(), ACTION)
        tokens = self.inference_model.denoiser.snippet_tokens(obs_tokens, actions)
        return tokens.reshape(b, n * tokens.shape[1], tokens.shape[2])

    def _position_dims(self, dim: int) -> list[int]:
        dims = self.config.guidance.position_dims
        return list(dims) if dims is not None else list(range(dim))

    def _cost_fn(self, preferences: list[Preference | None], state: Tensor, only: str | None = None,
                 step_state: Tensor | None = None):
        """J(normalised clean chunk) per sample, in physical units (eq. 12), for one chunk's preferences,
        given the normalised state features and h_phi's state input (`_step_force_state`, read where
        `value_force_model` is h_phi; by default the state features, which it is without
        `step_force_motion`); `only` keeps one of its terms (VALUE_TERMS), lambda_i J_i."""
        g, n_past = self.config.guidance, self.config.n_obs_steps - 1
        lambdas = {f"lambda_{t}": getattr(g, f"lambda_{t}") if only in (None, t) else 0.0 for t in VALUE_TERMS}
        head, force_fn = ((self.step_force_head, self._step_force_chunk_fn) if g.value_force_model == "h_phi"
                          else (self.force_head, self._force_fn))
        if g.value_force_model == "h_phi" and step_state is not None:
            state = step_state
        cost_settings = dict(lambdas, margin=g.margin, force_floor=g.force_floor)

        def positions_of(pref: Preference, actions: Tensor) -> Tensor:
            dim = (pref.regions[0].dim if pref.regions else len(pref.goal) if pref.goal else actions.shape[-1])
            return actions[..., self._position_dims(dim)]

        def cost(x0: Tensor, repeats: int = 1) -> Tensor:
            actions = self.stats.unnormalize(x0, ACTION)[:, n_past:]
            forces = None
            if head is not None and lambdas["lambda_force"] and \
                    any(p is not None and p.force_threshold for p in preferences):
                # clone(): `state` may be an inference-mode tensor (lerobot-eval).
                forces = force_fn(state.clone().repeat_interleave(repeats, 0)[:, None, :])(x0[:, n_past:])
            if all(p == preferences[0] for p in preferences) and preferences[0] is not None \
                    and not preferences[0].is_empty:
                # One preference for the whole batch (the usual case): one vectorised cost.
                pref = preferences[0]
                return preference_cost(pref, positions_of(pref, actions), forces, **cost_settings)
            parts = []
            for i, pref in enumerate(preferences):
                rows = slice(i * repeats, (i + 1) * repeats)
                if pref is None or pref.is_empty:
                    parts.append(x0.new_zeros(repeats))
                    continue
                parts.append(preference_cost(pref, positions_of(pref, actions[rows]),
                                             None if forces is None else forces[rows], **cost_settings))
            return torch.cat(parts)

        return cost

    def _guard_fn(self, preferences: list[Preference | None], state: Tensor):
        """Hard guardrail: project each action out of avoid regions (Newton steps on the SDF) and back
        under the force limit where g_phi predicts a violation (Newton steps on g_phi, each at most
        `guard_max_step` long: g_phi is a learned model, and where it is flat a full Newton step leaves
        the data by metres)."""
        g, n_past = self.config.guidance, self.config.n_obs_steps - 1

        def guard(chunk: Tensor) -> Tensor:
            out = []
            for i, pref in enumerate(preferences):
                a_norm = chunk[i : i + 1].clone()
                if pref is not None and pref.force_threshold and self.force_head is not None \
                        and not g.guard_each_step:  # with it the force projection is per executed step
                    force = self._force_fn(state[i : i + 1, None, :].clone())
                    a_norm = self._project_under_limit(force, a_norm, pref.force_threshold)
                actions = self.stats.unnormalize(a_norm, ACTION)
                if pref is not None and pref.regions:
                    dims = self._position_dims(pref.regions[0].dim)
                    pos = actions[..., dims]
                    sdf = lambda p: avoid_sdf(pref.regions, p)  # noqa: E731
                    for _ in range(g.guard_iters):
                        short = torch.clamp(g.margin - sdf(pos), min=0.0)
                        if not (short > 0).any():
                            break
                        short = torch.where(short > 0, short + 1e-3, short)  # land strictly outside
                        grad = input_gradient(sdf, pos)
                        pos = pos + short[..., None] * grad / grad.pow(2).sum(-1, keepdim=True).clamp_min(1e-12)
                    actions = actions.clone()
                    actions[..., dims] = pos
                a_norm = self.stats.normalize(actions, ACTION)
                a_norm[:, :n_past] = chunk[i : i + 1, :n_past]  # past steps are not executed: leave them
                out.append(a_norm)
            return torch.cat(out)

        return guard

    def _query_key(self, window: dict[str, Tensor], context: Tensor | None = None) -> np.ndarray:
        encoder = self._encoders[0]
        if context is not None and isinstance(encoder, PolicyEncoder):
            return encoder.key_from_context(context)  # the sampler's own context tokens: no re-encoding
        return encoder.encode_windows(self._raw_window(window))

    def retrieve(self, window: dict[str, Tensor], tasks: list[str] | None = None,
                 context: Tensor | None = None) -> dict | None:
        """Query PrefMem with the observation window (or, given instructions and a text encoder, with
        the instruction): returns entry indices (B, N), similarities and the top entries' preferences."""
        memory = self.memory
        if memory is None:
            return None
        text_encoder = self._encoders[1]
        top_n = min(self.config.memory.top_n, len(memory))
        if tasks is not None and text_encoder is not None and any(tasks) and (
                memory.text_embeddings is not None or getattr(text_encoder, "supports_text", False)):
            result = memory.query_text(text_encoder.encode_texts(list(tasks)), top_n)
        else:
            result = memory.query(self._query_key(window, context), top_n)
        preferences = [memory.preferences[int(i)] for i in result.indices[:, 0]]
        if self.config.memory.force_limit_from == "strictest":
            preferences = [_with_strictest_limit(p, [memory.preferences[int(j)] for j in row])
                           for p, row in zip(preferences, result.indices, strict=True)]
        return {"indices": result.indices, "scores": result.scores, "preferences": preferences}

    def chunk_guidance(self, window: dict[str, Tensor], tasks: list[str] | None = None,
                       context: Tensor | None = None) -> ChunkGuidance:
        """Everything the sampler needs for this chunk: prompt tokens, the cost J, the guardrail."""
        mode, g = self.config.sampler, self.config.guidance
        terms = MODE_TERMS[mode]
        if not terms:
            return ChunkGuidance()
        batch = window[OBS_STATE].shape[0]
        if context is None:
            context = self.inference_model.context_tokens(window)
        retrieval = self.retrieve(window, tasks, context)
        self.last_retrieval = retrieval
        preferences: list[Preference | None] = [None] * batch
        if retrieval is not None:
            preferences = self._in_current_scene(list(retrieval["preferences"]), window)
        if self.config.guidance.preference is not None:
            fixed = Preference.parse(self.config.guidance.preference)
            preferences = [fixed if p is None else p.merged_with(fixed) for p in preferences]
        for i, stated in self._stated.items():  # an explicit statement takes priority
            if i < batch:
                preferences[i] = stated if preferences[i] is None else preferences[i].merged_with(stated)
        preferences = self._without_reached_goals(preferences, window)
        self._goals_until_done = self._goals_with_done_flag(preferences) if terms & {"value", "sr"} else []
        limits = [(i, p.force_threshold) for i, p in enumerate(preferences)  # a region-only preference: None
                  if p is not None and p.force_threshold is not None and 0 < p.force_threshold < math.inf]
        replans = "value" in terms and (g.replan_on_force or g.replan_on_predicted_force)
        each_step = "guard" in terms and g.guard_each_step
        for name, used in (("replan_on_predicted_force", replans and g.replan_on_predicted_force),
                           ("guard_each_step", each_step),
                           ("value_force_model", "value" in terms and g.value_force_model == "h_phi")):
            if used and self.step_force_head is None:
                raise ValueError(f"`guidance.{name}` needs a step force model h_phi, which this checkpoint "
                                 "lacks; add one with `lerobot-ragdiff-fit-force --rollouts=N`.")
        self._guiding_force_limits = limits if replans else []
        self._step_guard_limits = limits if each_step else []
        state = self._state_features(window)
        guidance = ChunkGuidance()
        if "attn" in terms:
            if not self.model.supports_prompts:
                raise ValueError(f"sampler={mode} needs I-Atten, which a wrapped `diffusion` (U-Net) base cannot "
                                 "do (no cross-attention); use dp, cg, sr or value.")
            if retrieval is None:
                raise ValueError(f"sampler={mode} needs a memory: set --policy.memory.path or repo_id")
            guidance.prompt = self.prompt_tokens(self.memory.snippet(retrieval["indices"]))
            guidance.prompt_valid = torch.as_tensor(
                retrieval["scores"][:, 0] >= self.config.memory.ood_threshold, device=state.device)
        if any(p is not None and not p.is_empty for p in preferences):
            step_state = self._step_force_state(window) if self.step_force_head is not None else None
            guidance.cost_fn = self._cost_fn(preferences, state, step_state=step_state)
            if self.config.guidance.value_term_weights:
                guidance.term_cost_fns = {t: self._cost_fn(preferences, state, only=t, step_state=step_state)
                                          for t in VALUE_TERMS}
            guidance.guard_fn = self._guard_fn(preferences, state)
        if "cg" in terms and self.cg_classifier is not None:
            guidance.classifier_fn = lambda x, t: self.cg_classifier(x, t, context)
        return guidance

    def _in_current_scene(self, preferences: list[Preference | None], window: dict[str, Tensor]) -> list:
        """Retrieved preferences with a discrete choice -> goals at the chosen object's current position
        (`guidance.choice_targets`); the remembered scene's goal and regions do not apply here."""
        targets = self.config.guidance.choice_targets
        if not targets or OBS_ENV_STATE not in window:
            return preferences
        env_state = self._current(window, OBS_ENV_STATE)
        out = []
        for i, pref in enumerate(preferences):
            dims = targets.get(str(pref.choice)) if pref is not None and pref.choice is not None else None
            if dims is None:
                out.append(pref)
                continue
            if max(dims) >= env_state.shape[-1]:
                raise ValueError(f"guidance.choice_targets[{pref.choice}] = {dims} is out of range for a "
                                 f"{env_state.shape[-1]}-dim observation.environment_state")
            goal = tuple(float(v) for v in env_state[i, list(dims)])
            out.append(Preference(force_threshold=pref.force_threshold, goal=goal, choice=pref.choice,
                                  instruction=pref.instruction))
        return out

    def _without_reached_goals(self, preferences: list[Preference | None], window: dict[str, Tensor]) -> list:
        """Preferences whose choice is done (`guidance.choice_done`, e.g. the drink is held) lose their
        goal: it said where to reach, and pulling back to it would keep the arm from going on (lifting)."""
        if not self.config.guidance.choice_done or OBS_ENV_STATE not in window:
            return preferences
        env_state = self._current(window, OBS_ENV_STATE)
        out = []
        for i, pref in enumerate(preferences):
            dim = self._choice_done_dim(pref)
            if dim is not None and dim >= env_state.shape[-1]:
                raise ValueError(f"guidance.choice_done[{pref.choice}] = {dim} is out of range for a "
                                 f"{env_state.shape[-1]}-dim observation.environment_state")
            if dim is not None and pref.goal is not None and self._flag_set(env_state, i, dim):
                pref = dataclasses.replace(pref, goal=None)
            out.append(pref)
        return out

    def _choice_done_dim(self, pref: Preference | None) -> int | None:
        """The environment-state dim that says `pref`'s choice is achieved (`guidance.choice_done`)."""
        done = self.config.guidance.choice_done
        return done.get(str(pref.choice)) if done and pref is not None and pref.choice is not None else None

    def _goals_with_done_flag(self, preferences: list[Preference | None]) -> list[tuple[int, int]]:
        """(sample, environment-state dim) of each goal that `guidance.choice_done` will end."""
        return [(i, dim) for i, p in enumerate(preferences)
                if p is not None and p.goal is not None and (dim := self._choice_done_dim(p)) is not None]

    def _guided_goal_reached(self, batch: dict[str, Tensor]) -> bool:
        """Whether a goal the current chunk was guided to is now reached (its choice_done flag is set)."""
        if not self._goals_until_done or OBS_ENV_STATE not in batch:
            return False
        env_state = self._current(batch, OBS_ENV_STATE)
        return any(self._flag_set(env_state, i, dim) for i, dim in self._goals_until_done if i < env_state.shape[0])

    def _guiding_force_limit_exceeded(self, batch: dict[str, Tensor], state: Tensor | None) -> bool:
        """Whether a sample's measured force is over the limit that guided its current chunk
        (`guidance.replan_on_force`), or h_phi predicts, from the current normalised state features
        `state` (B, F), that its next planned action will press over `replan_force_fraction` of it
        (`guidance.replan_on_predicted_force`)."""
        g = self.config.guidance
        if not self._guiding_force_limits:
            return False
        if g.replan_on_force and OBS_FORCE in batch:
            force = self._current(batch, OBS_FORCE)
            if any(float(force[i].max()) > limit for i, limit in self._guiding_force_limits if i < len(force)):
                return True
        if g.replan_on_predicted_force:
            force = self._step_force_fn(state)(self._queues[ACTION][0])
            return any(float(force[i]) > limit * g.replan_force_fraction
                       for i, limit in self._guiding_force_limits if i < len(force))
        return False

    @staticmethod
    def _flag_set(env_state: Tensor, sample: int, dim: int) -> bool:
        """A `choice_done` flag of the physical environment state counts as set from 0.5 up."""
        return float(env_state[sample, dim]) >= 0.5

    def _current(self, obs: dict[str, Tensor], key: str) -> Tensor:
        """The latest `key` of a window (B, T, D) or a step (B, D), in physical units (B, D)."""
        value = obs[key]
        return self.stats.unnormalize(value[:, -1] if value.ndim == 3 else value, key)

    # --- run-time preferences ------------------------------------------------------------------------------
    def _observe_stated(self, vectors: Tensor) -> bool:
        """Read the preferences stated through `observation.preference`; True if any is new."""
        changed = False
        for i, pref in enumerate(decode_batch(vectors, self.config.guidance.preference_codec)):
            if pref is not None and self._stated.get(i) != pref:
                self._stated[i] = pref
                changed = True
        return changed

    @torch.no_grad()
    def update_preference(self, preference: Preference | dict | str, env_index: int | None = None) -> dict | None:
        """State a preference at run time (Python API).

        It takes priority for the rest of the episode and, with a memory attached, goes through the δ
        rule (`remember_stated`) now and at every later chunk of the episode. Returns the memory's
        update record.
        """
        preference = Preference.parse(preference)
        rows = [env_index] if env_index is not None else list(range(max(1, self._batch_size())))
        for i in rows:
            self._stated[i] = preference
        return self.remember_stated(rows)

    @torch.no_grad()
    def remember_stated(self, rows: list[int] | None = None) -> dict | None:
        """Write the stated preferences into the memory for the current window (paper §IV-C d): the
        nearest entries' preference is overwritten when their similarity >= `memory.delta`, else a new
        entry is appended from the current window and the last chunk. Called at every chunk while a
        statement is in force, so the preference is remembered in every context it was stated in."""
        memory = self.memory
        rows = sorted(self._stated) if rows is None else rows
        if memory is None or not rows or not self._queues[OBS_STATE]:
            return None
        window = self._queued_window()
        keys = self._query_key(window)
        raw = self._raw_window(window)
        if self._last_chunk is None:
            # A statement before the episode's first chunk: the entry's snippet is drawn on a forked random
            # stream, so the episode's own chunks get the same noise as without a memory (every mode then
            # samples an episode from the same noise: common random numbers).
            device = window[OBS_STATE].device
            with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
                self._last_chunk = self.inference_model.sample_chunk(window, ChunkGuidance(), "dp")
        actions = self.stats.unnormalize(self._last_chunk, ACTION)
        record = None
        for i in rows:
            if i >= keys.shape[0]:
                continue
            snippet = {k: v[i].cpu().numpy() for k, v in raw.items()}
            snippet[ACTION] = actions[i].cpu().numpy()
            record = memory.update(keys[i], self._stated[i], self.config.memory.delta, self.config.memory.top_n,
                                   window=snippet)
        if self.config.memory.persist_updates and self.config.memory.path:
            memory.save(self.config.memory.path)
        return record

    def _batch_size(self) -> int:
        return self._queues[OBS_STATE][-1].shape[0] if self._queues[OBS_STATE] else 1


def _with_strictest_limit(nearest: Preference, retrieved: list[Preference]) -> Preference:
    """The nearest entry's preference with the lowest force limit among the retrieved entries."""
    limits = [p.force_threshold for p in retrieved if p.force_threshold is not None]
    return dataclasses.replace(nearest, force_threshold=min(limits)) if limits else nearest


class ObservationTokenizer(nn.Module):
    """Observation window -> context tokens C (B, T_c, d), using LeRobot's own encoders.

    Low-dimensional inputs are linear embeddings; each camera goes through LeRobot's
    `DiffusionRgbEncoder` (ResNet + spatial softmax) and a linear projection to d. With
    `obs_encoder_layers` a transformer encoder then lets the tokens attend to each other.
    """

    def __init__(self, config: RagDiffConfig):
        super().__init__()
        self.config = config
        d = config.d_model
        feature_dims = [config.robot_state_feature.shape[0]]
        if config.env_state_feature:
            feature_dims.append(config.env_state_feature.shape[0])
        self.num_cameras = len(config.image_features)
        if self.num_cameras:
            if config.use_separate_rgb_encoder_per_camera:
                self.rgb_encoder = nn.ModuleList(DiffusionRgbEncoder(config) for _ in range(self.num_cameras))
                image_dim = self.rgb_encoder[0].feature_dim
            else:
                self.rgb_encoder = DiffusionRgbEncoder(config)
                image_dim = self.rgb_encoder.feature_dim
            feature_dims += [image_dim] * self.num_cameras

        if config.obs_token_layout == "per_modality":
            self.embeds = nn.ModuleList(nn.Linear(dim, d) for dim in feature_dims)
            tokens_per_step = len(feature_dims)
        else:  # per_step
            self.embeds = nn.ModuleList([nn.Linear(sum(feature_dims), d)])
            tokens_per_step = 1
        self.num_tokens = config.n_obs_steps * tokens_per_step
        self.pos_emb = nn.Parameter(torch.zeros(1, self.num_tokens, d))
        nn.init.normal_(self.pos_emb, std=0.02)
        self.encoder = None
        if config.obs_encoder_layers:
            layer = nn.TransformerEncoderLayer(d, config.n_heads, config.dim_feedforward, config.dropout,
                                               activation="gelu", batch_first=True, norm_first=True)
            self.encoder = nn.TransformerEncoder(layer, config.obs_encoder_layers, enable_nested_tensor=False)

    def _image_features(self, images: Tensor) -> list[Tensor]:
        """(B, S, N, C, H, W) -> N tensors (B, S, F)."""
        b, s = images.shape[:2]
        if self.config.use_separate_rgb_encoder_per_camera:
            per_camera = einops.rearrange(images, "b s n ... -> n (b s) ...")
            feats = [enc(x) for enc, x in zip(self.rgb_encoder, per_camera, strict=True)]
        else:
            flat = self.rgb_encoder(einops.rearrange(images, "b s n ... -> (b s n) ..."))
            feats = list(einops.rearrange(flat, "(b s n) f -> n (b s) f", b=b, s=s))
        return [einops.rearrange(f, "(b s) f -> b s f", b=b, s=s) for f in feats]

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        feats = [batch[OBS_STATE]]
        if self.config.env_state_feature:
            feats.append(batch[OBS_ENV_STATE])
        if self.num_cameras:
            feats += self._image_features(batch[OBS_IMAGES])
        if self.config.obs_token_layout == "per_modality":
            # (B, S, M, d) -> tokens ordered step-major: step 0's modalities, then step 1's, ...
            tokens = torch.stack([emb(f) for emb, f in zip(self.embeds, feats, strict=True)], dim=2)
            tokens = tokens.flatten(1, 2)
        else:
            tokens = self.embeds[0](torch.cat(feats, dim=-1))
        tokens = tokens + self.pos_emb
        return tokens if self.encoder is None else self.encoder(tokens)


class CrossAttention(nn.Module):
    """Multi-head cross-attention with explicit projections so memory keys/values can be cached."""

    def __init__(self, d_model: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads = n_heads
        self.dropout = dropout
        self.q_proj = nn.Linear(d_model, d_model)
        self.k_proj = nn.Linear(d_model, d_model)
        self.v_proj = nn.Linear(d_model, d_model)
        self.out_proj = nn.Linear(d_model, d_model)

    def _heads(self, x: Tensor) -> Tensor:  # (B, T, h*e) -> (B, h, T, e); view/transpose: hot path
        return x.view(x.shape[0], x.shape[1], self.n_heads, -1).transpose(1, 2)

    def memory_kv(self, memory: Tensor) -> tuple[Tensor, Tensor]:
        return self._heads(self.k_proj(memory)), self._heads(self.v_proj(memory))

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor], mask: Tensor | None = None) -> Tensor:
        q = self._heads(self.q_proj(x))
        k, v = kv
        if q.shape[0] != k.shape[0]:  # one memory shared by several samples of the same observation
            k = k.repeat_interleave(q.shape[0] // k.shape[0], dim=0)
            v = v.repeat_interleave(q.shape[0] // v.shape[0], dim=0)
        if mask is not None:
            mask = mask[:, None, None, :]  # (B, T_mem) -> broadcast over heads and queries
            if mask.shape[0] != q.shape[0]:
                mask = mask.repeat_interleave(q.shape[0] // mask.shape[0], dim=0)
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.out_proj(out.transpose(1, 2).flatten(2))


class SelfAttention(nn.Module):
    def __init__(self, d_model: int, n_heads: int, dropout: float, causal: bool):
        super().__init__()
        self.n_heads = n_heads
        self.dropout = dropout
        self.causal = causal
        self.qkv_proj = nn.Linear(d_model, 3 * d_model)
        self.out_proj = nn.Linear(d_model, d_model)

    def forward(self, x: Tensor) -> Tensor:
        b, t, _ = x.shape
        q, k, v = self.qkv_proj(x).view(b, t, 3, self.n_heads, -1).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(
            q, k, v, is_causal=self.causal, dropout_p=self.dropout if self.training else 0.0
        )
        return self.out_proj(out.transpose(1, 2).flatten(2))


class DecoderBlock(nn.Module):
    """Pre-norm block: self-attention over action tokens, cross-attention to memory, MLP."""

    def __init__(self, config: RagDiffConfig):
        super().__init__()
        d = config.d_model
        self.norm1 = nn.LayerNorm(d)
        self.self_attn = SelfAttention(d, config.n_heads, config.dropout, config.causal_attn)
        self.norm2 = nn.LayerNorm(d)
        self.cross_attn = CrossAttention(d, config.n_heads, config.dropout)
        self.norm3 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(
            nn.Linear(d, config.dim_feedforward),
            nn.GELU(),
            nn.Dropout(config.dropout),
            nn.Linear(config.dim_feedforward, d),
        )
        self.drop = nn.Dropout(config.dropout)

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor], mask: Tensor | None) -> Tensor:
        x = x + self.drop(self.self_attn(self.norm1(x)))
        x = x + self.drop(self.cross_attn(self.norm2(x), kv, mask))
        return x + self.drop(self.mlp(self.norm3(x)))


class TransformerDenoiser(nn.Module):
    """ε_θ(A^k, k | memory): predicts the noise (or the clean chunk) of a noisy action chunk.

    `memory` is the context C, or [C; P] with retrieved prompt tokens P. `memory_kv` turns it into
    per-block keys and values once; `forward` then runs one denoising step on them.
    """

    def __init__(self, config: RagDiffConfig):
        super().__init__()
        d = config.d_model
        action_dim = config.action_feature.shape[0]
        self.action_embed = nn.Linear(action_dim, d)
        self.action_pos_emb = nn.Parameter(torch.zeros(1, config.horizon, d))
        nn.init.normal_(self.action_pos_emb, std=0.02)
        self.step_embed = nn.Sequential(
            DiffusionSinusoidalPosEmb(d), nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d)
        )
        self.memory_norm = nn.LayerNorm(d)
        self.blocks = nn.ModuleList(DecoderBlock(config) for _ in range(config.n_layers))
        self.out_norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, action_dim)

    def embed_actions(self, actions: Tensor) -> Tensor:
        """Action chunk (B, T, D_a) -> action tokens (B, T, d) in the shared action-token space."""
        return self.action_embed(actions) + self.action_pos_emb[:, : actions.shape[1]]

    def snippet_tokens(self, context: Tensor, actions: Tensor) -> Tensor:
        """Prompt tokens of snippets: their context tokens (B, T_c, d), then their normalised action
        chunks (B, T, D_a) through the action embedding -> (B, T_c + T, d). I-Atten and
        `prompt_training` both build P with this."""
        return torch.cat([context, self.embed_actions(actions)], dim=1)

    def memory_kv(self, context: Tensor, prompt: Tensor | None = None) -> MemoryKV:
        """Keys/values of the cross-attention memory: the context C, or [C; P] with prompt tokens P."""
        memory = context if prompt is None else torch.cat([context, prompt], dim=1)
        memory = self.memory_norm(memory)
        return [block.cross_attn.memory_kv(memory) for block in self.blocks]

    def forward(
        self, noisy_actions: Tensor, timestep: Tensor, kv: MemoryKV, mask: Tensor | None = None
    ) -> Tensor:
        x = self.embed_actions(noisy_actions) + self.step_embed(timestep)[:, None, :]
        for block, block_kv in zip(self.blocks, kv, strict=True):
            x = block(x, block_kv, mask)
        return self.head(self.out_norm(x))


class RagDiffModel(nn.Module):
    """Observation tokenizer + transformer denoiser + diffusers noise scheduler."""

    supports_prompts = True  # cross-attention memory: I-Atten prompt tokens can be added

    def __init__(self, config: RagDiffConfig):
        super().__init__()
        self.config = config
        self.obs_tokenizer = ObservationTokenizer(config)
        self.denoiser = TransformerDenoiser(config)
        self.noise_scheduler = _make_noise_scheduler(
            config.noise_scheduler_type,
            num_train_timesteps=config.num_train_timesteps,
            beta_start=config.beta_start,
            beta_end=config.beta_end,
            beta_schedule=config.beta_schedule,
            clip_sample=config.clip_sample,
            clip_sample_range=config.clip_sample_range,
            prediction_type=config.prediction_type,
        )
        self.num_inference_steps = config.num_inference_steps or config.num_train_timesteps
        if config.compile_model:
            # Compile the per-step denoiser call only (the module, and so the checkpoint's keys, stay
            # as they are); dynamic shapes because the batched I-Atten pass doubles the batch.
            self.denoiser.forward = torch.compile(self.denoiser.forward, mode=config.compile_mode, dynamic=True)

    @property
    def context_dim(self) -> int:
        return self.config.d_model

    def context_tokens(self, batch: dict[str, Tensor]) -> Tensor:
        return self.obs_tokenizer(batch)

    def sample_chunk(self, batch: dict[str, Tensor], guidance: ChunkGuidance | None = None, mode: str = "dp",
                     noise: Tensor | None = None, context: Tensor | None = None) -> Tensor:
        """Sample a whole normalised chunk (B, horizon, action_dim) from an observation window."""
        n_obs_steps = batch[OBS_STATE].shape[1]
        if n_obs_steps != self.config.n_obs_steps:
            raise ValueError(f"Expected {self.config.n_obs_steps} observation steps, got {n_obs_steps}.")
        context = self.context_tokens(batch) if context is None else context
        return sample_actions(self, context, guidance, mode, noise=noise)

    def _training_prompts(self, context: Tensor, actions: Tensor, episodes: Tensor | None
                          ) -> tuple[Tensor | None, Tensor | None]:
        """`config.prompt_training`: prompt tokens for a random fraction of the batch, each from its most
        similar sample of another episode, tokenised as I-Atten tokenises a retrieved snippet (context
        tokens, then the chunk through the action embedding). Returns (P, memory mask) or (None, None)."""
        b = context.shape[0]
        if not (self.training and self.config.prompt_training > 0 and b > 1):
            return None, None
        keys = F.normalize(context.detach().mean(1), dim=-1)
        similarity = keys @ keys.T
        other = ~torch.eye(b, dtype=torch.bool, device=context.device)
        if episodes is not None:  # a neighbour from the same episode would all but give the answer away
            ep = episodes.reshape(b)
            other &= ep[:, None] != ep[None, :]
        similarity = similarity.masked_fill(~other, -2.0)
        neighbour = similarity.argmax(1)
        prompted = (torch.rand(b, device=context.device) < self.config.prompt_training) & other.any(1)
        prompt = self.denoiser.snippet_tokens(context[neighbour], actions[neighbour])
        mask = torch.cat([torch.ones_like(context[..., 0], dtype=torch.bool),
                          prompted[:, None].expand(b, prompt.shape[1])], dim=1)
        return prompt, mask

    def compute_loss(self, batch: dict[str, Tensor], return_context: bool = False):
        if OBS_IMAGES not in batch and OBS_ENV_STATE not in batch:
            raise ValueError("The batch needs images or `observation.environment_state`.")
        trajectory = batch[ACTION]
        if trajectory.shape[1] != self.config.horizon:
            raise ValueError(f"Expected an action chunk of {self.config.horizon} steps, got {trajectory.shape[1]}.")
        context = self.context_tokens(batch)
        prompt, mask = self._training_prompts(context, trajectory, batch.get("episode_index"))
        kv = self.denoiser.memory_kv(context, prompt)
        eps = torch.randn_like(trajectory)
        timesteps = torch.randint(
            0, self.noise_scheduler.config.num_train_timesteps, (trajectory.shape[0],), device=trajectory.device
        )
        noisy = self.noise_scheduler.add_noise(trajectory, eps, timesteps)
        pred = self.denoiser(noisy, timesteps, kv, mask)
        target = eps if self.config.prediction_type == "epsilon" else trajectory
        loss = F.mse_loss(pred, target, reduction="none")
        if self.config.do_mask_loss_for_padding:
            if "action_is_pad" not in batch:
                raise ValueError("`do_mask_loss_for_padding=True` needs `action_is_pad` in the batch.")
            mask = (~batch["action_is_pad"]).unsqueeze(-1)
            loss = (loss * mask).sum() / (mask.sum() * loss.shape[-1]).clamp_min(1)
        else:
            loss = loss.mean()
        return (loss, context) if return_context else loss
