"""The force models of a policy: g_phi, read by the force value function, and h_phi, read per executed step.

`ForceModels` holds both heads (heads.py) with what turns a policy's normalised windows and actions into
their inputs, their training losses, their predictions in physical units and the Newton projection of
an action under a force limit. The policy trains them beside the denoiser; `force_fit.py` fits them on
demonstrations or rollouts through the same methods.
"""

from collections.abc import Callable

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from .configuration_ragdiff import RagDiffConfig
from .heads import ContactForceModel, ForcePredictor, StepForceModel
from .keys import OBS_FORCE
from .normalization import PolicyStatistics
from .sampling import input_gradient

# A force model as guidance reads it: normalised actions (..., A) -> force in physical units (...).
ForceFn = Callable[[Tensor], Tensor]


def position_dims(config: RagDiffConfig, dim: int) -> list[int]:
    """The action dimensions commanding a `dim`-dimensional position (`guidance.position_dims`, by
    default the first `dim`)."""
    dims = config.guidance.position_dims
    return list(dims) if dims is not None else list(range(dim))


def state_features(config: RagDiffConfig, window: dict[str, Tensor], step: int = -1) -> Tensor:
    """Normalised state (+ environment state) of one observation step of a window (B, T, ...): g_phi's s."""
    feats = [window[OBS_STATE][:, step]]
    if config.env_state_feature:
        feats.append(window[OBS_ENV_STATE][:, step])
    return torch.cat(feats, dim=-1)


class ForceModels(nn.Module):
    """g_phi (`force_head`: a transition or a contact model, `force_model`) and h_phi (`step_force_head`,
    `step_force_model`), each None where the config does not ask for it."""

    def __init__(self, config: RagDiffConfig, stats: PolicyStatistics):
        super().__init__()
        self.config = config
        # The policy's statistics, read here but saved once, under the policy's own `stats.` keys.
        object.__setattr__(self, "stats", stats)
        self.force_head = None
        self.step_force_head = None
        has_force = OBS_FORCE in config.input_features
        if config.force_head and has_force:
            self.force_head = self._make_force_head()
        if config.step_force_model:
            if not has_force:
                raise ValueError("`step_force_model` needs `observation.force` among the input features.")
            self.step_force_head = self.make_step_force_head()

    # --- heads ----------------------------------------------------------------------------------------
    def _make_force_head(self) -> nn.Module:
        cfg = self.config
        action_dim = cfg.action_feature.shape[0]
        if cfg.force_model == "transition":
            return ForcePredictor(self.state_dim, action_dim, cfg.aux_hidden_dim)
        dims = self._check_tool_dims()
        env_dim = cfg.env_state_feature.shape[0] if cfg.env_state_feature else 0
        anchors = cfg.force_anchor_dims
        if anchors:
            if max(anchors) >= env_dim:
                raise ValueError(f"`force_anchor_dims` {list(anchors)} must index `observation.environment_state` "
                                 f"(dimension {env_dim}).")
            return ContactForceModel(len(anchors), 0, cfg.aux_hidden_dim)  # one relative position per point
        return ContactForceModel(len(dims), env_dim, cfg.aux_hidden_dim)

    def make_step_force_head(self) -> StepForceModel:
        """A new, untrained h_phi for the config's step-force inputs (it is not installed)."""
        cfg = self.config
        return StepForceModel(self.state_dim, cfg.action_feature.shape[0], self.step_force_tool_dim(),
                              cfg.aux_hidden_dim)

    def step_force_tool_dim(self) -> int:
        """The number of h_phi's tool inputs (`step_force_inputs`), its settings checked against the features."""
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

    @property
    def state_dim(self) -> int:
        """The size of the state features (`state_features`)."""
        dim = self.config.robot_state_feature.shape[0]
        if self.config.env_state_feature:
            dim += self.config.env_state_feature.shape[0]
        return dim

    @property
    def tool_dims(self) -> list[int]:
        """The action dimensions commanding the tool position `force_position_dims`."""
        return position_dims(self.config, len(self.config.force_position_dims))

    # --- inputs ---------------------------------------------------------------------------------------
    def state_features(self, window: dict[str, Tensor], step: int = -1) -> Tensor:
        return state_features(self.config, window, step)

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

    def step_force_state(self, window: dict[str, Tensor], step: int = -1) -> Tensor:
        """h_phi's state input from a normalised window (B, T, ...): the state features of observation
        `step` and, with `step_force_motion`, the tool position (normalised state) one observation before
        (at the window's first step the same one: the queue repeats an episode's first observation)."""
        state = self.state_features(window, step)
        if not self.config.step_force_motion:
            return state
        robot = window[OBS_STATE]
        at = step % robot.shape[1]
        return torch.cat([state, robot[:, max(at - 1, 0), list(self.config.force_position_dims)]], dim=-1)

    def _in_action_units(self, tool: Tensor, action: Tensor) -> Tensor:
        """A physical tool position (..., P) in the action's normalisation, at the dimensions commanding
        it: written into a detached copy of the normalised `action` (..., A)."""
        at_tool = self.stats.unnormalize(action.detach(), ACTION).clone()
        at_tool[..., self.tool_dims] = tool
        return self.stats.normalize(at_tool, ACTION)[..., self.tool_dims]

    def step_force_inputs(self, state: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """h_phi's inputs from its state input (`step_force_state`, (..., F)) and normalised actions
        (..., A): the state features, the action and the tool inputs. Those are the commanded tool offset
        (commanded minus measured position, in the action's normalisation) and, as configured, the last
        displacement (measured now minus one observation before) and both positions and the
        displacement in the pushed object's frame (`step_force_frame_dims`)."""
        cfg = self.config
        dims, n_state, n_feat = list(cfg.force_position_dims), cfg.robot_state_feature.shape[0], self.state_dim
        commanded = self.tool_dims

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

            slope = self.action_unit_slope(action)
            target = self.stats.unnormalize(action, ACTION)[..., commanded]
            inputs += [in_frame(tool - origin) / StepForceModel.FRAME_SCALE,
                       in_frame(target - origin) / StepForceModel.FRAME_SCALE]
            if cfg.step_force_motion:
                inputs.append(in_frame(displacement) / StepForceModel.OFFSET_SCALE)
        shape = action.shape[:-1]
        return state[..., :n_feat], action, torch.cat([x.expand(*shape, x.shape[-1]) for x in inputs], dim=-1)

    def action_unit_slope(self, like: Tensor) -> Tensor:
        """Normalised action units per physical unit, averaged over the dimensions commanding the tool:
        one scale for both axes, so that positions rotated into an object's frame keep their lengths."""
        commanded = self.tool_dims
        one = like.new_zeros(self.config.action_feature.shape[0])
        one[commanded] = 1.0
        return (self.stats.normalize(one, ACTION) - self.stats.normalize(torch.zeros_like(one), ACTION))[commanded].mean()

    # --- losses ---------------------------------------------------------------------------------------
    def force_loss(self, batch: dict[str, Tensor]) -> Tensor:
        """g_phi's loss on a normalised training batch (B, T, ...) against `observation.force`."""
        measured = batch[OBS_FORCE].detach()
        if self.config.force_model == "contact":
            # Every observation step: the force measured with the tool where it was.
            env = batch[OBS_ENV_STATE].detach() if self.config.env_state_feature else None
            pred = self.force_head(*self._contact_inputs(batch[OBS_STATE].detach(), env))
            return F.mse_loss(pred, measured.reshape(pred.shape))
        # Pair (s_t, a_t) with the force measured at the next observation.
        nxt = min(1, self.config.n_obs_steps - 1)
        pred = self.force_head(self.state_features(batch, step=0).detach(), batch[ACTION][:, 0].detach())
        return F.mse_loss(pred, measured[:, nxt].reshape(pred.shape))

    def step_force_loss(self, batch: dict[str, Tensor]) -> Tensor:
        """h_phi on (s_t, a_t) pairs against the force measured at the next observation (with
        `step_force_motion`, s_t is the window's second observation, whose displacement the first gives)."""
        step = int(self.config.step_force_motion)
        if self.config.step_force_motion and self.config.n_obs_steps < 3:
            raise ValueError("Training h_phi with `step_force_motion` beside the denoiser needs n_obs_steps >= 3 "
                             "(a step before the state and one after); fit it on rollouts instead "
                             "(`lerobot-ragdiff-fit-force --rollouts=N`).")
        nxt = min(step + 1, self.config.n_obs_steps - 1)
        inputs = self.step_force_inputs(self.step_force_state(batch, step=step).detach(),
                                        batch[ACTION][:, step].detach())
        pred = self.step_force_head(*inputs)
        return F.mse_loss(pred, self.step_force_target(batch[OBS_FORCE][:, nxt].detach()).reshape(pred.shape))

    def step_force_target(self, force: Tensor) -> Tensor:
        """h_phi's target for a normalised `observation.force` (..., 1): the force in units of
        `step_force_scale`, or as it is without one."""
        scale = self.config.step_force_scale
        return force if scale is None else self.stats.unnormalize(force, OBS_FORCE) / scale

    # --- predictions in physical units ----------------------------------------------------------------
    def _in_physical_units(self, normalised: ForceFn) -> ForceFn:
        """A force model's normalised prediction (...) as a force in physical units (...)."""
        return lambda x: self.stats.unnormalize(normalised(x).unsqueeze(-1), OBS_FORCE).squeeze(-1)

    def _step_force_in_physical_units(self, predicted: ForceFn) -> ForceFn:
        """h_phi's prediction (...) as a force in physical units (...): times `step_force_scale`."""
        scale = self.config.step_force_scale
        return self._in_physical_units(predicted) if scale is None else (lambda x: predicted(x) * scale)

    def step_force(self, state: Tensor) -> ForceFn:
        """h_phi as the replan check and the per-step guardrail use it: normalised actions (..., A) ->
        predicted force in physical units (...), given h_phi's state input (`step_force_state`, (..., F))."""
        return self._step_force_in_physical_units(
            lambda action: self.step_force_head(*self.step_force_inputs(state, action)))

    def chunk_force(self, state: Tensor) -> ForceFn:
        """g_phi as the value functions use it: normalised chunk (B, T, A) -> predicted force in
        physical units (B, T), given the normalised state features (B, 1, F) of the chunk's context."""
        if self.config.force_model == "transition":
            def normalised(x: Tensor) -> Tensor:
                return self.force_head(state, x)
        else:
            dims, n_state = list(self.config.force_position_dims), self.config.robot_state_feature.shape[0]
            env = state[..., n_state:] if self.config.env_state_feature else None
            current = self.stats.unnormalize(state[..., :n_state], OBS_STATE)
            commanded = self.tool_dims

            def normalised(x: Tensor) -> Tensor:
                # The tool tracks its targets, so step tau's force is the force at the commanded
                # position, written in the state's own normalisation.
                s = current.expand(*x.shape[:-1], n_state).clone()
                s[..., dims] = self.stats.unnormalize(x, ACTION)[..., commanded]
                return self.force_head(*self._contact_inputs(self.stats.normalize(s, OBS_STATE), env))

        return self._in_physical_units(normalised)

    def chunk_step_force(self, state: Tensor) -> ForceFn:
        """h_phi over a chunk (`guidance.value_force_model="h_phi"`): normalised chunk (B, T, A) ->
        predicted force in physical units (B, T), given h_phi's state input (`step_force_state`,
        (B, 1, F)) at the current observation. Step 0 reads the measured tool position; step tau the
        commanded position of step tau-1, which the tool tracks (and with `step_force_motion` the one
        before as its previous position); the rest of the state stays the current one."""
        dims, n_state = list(self.config.force_position_dims), self.config.robot_state_feature.shape[0]
        n_feat, commanded = self.state_dim, self.tool_dims

        def normalised(x: Tensor) -> Tensor:
            s = state.expand(*x.shape[:-1], state.shape[-1])
            robot = self.stats.unnormalize(s[..., :n_state], OBS_STATE).clone()
            robot[:, 1:, dims] = self.stats.unnormalize(x[:, :-1], ACTION)[..., commanded]
            robot = self.stats.normalize(robot, OBS_STATE)
            parts = [robot, s[..., n_state:n_feat]]
            if self.config.step_force_motion:
                parts.append(torch.cat([s[:, :1, n_feat:], robot[:, :-1, dims]], dim=1))
            return self.step_force_head(*self.step_force_inputs(torch.cat(parts, dim=-1), x))

        return self._step_force_in_physical_units(normalised)

    def project_under_limit(self, force: ForceFn, a_norm: Tensor, limit: float) -> Tensor:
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
