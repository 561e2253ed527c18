"""Auxiliary heads trained by `lerobot-train` beside the denoiser, on detached inputs.

- `ForcePredictor` g_phi(s, a) -> f: the differentiable force model of the force value function (eq. 9),
  a transition model: the force one step after action a is issued in state s.
- `ContactForceModel` g_phi(x, e) -> f: the same role as a contact model: the force with the tool at
  position x in scene e, evaluated at the positions the chunk commands.
- `StepForceModel` h_phi(s, a) -> f: the force one step after the tool is commanded to a from s, for
  the per-step guardrail (`guidance.guard_each_step`), fitted on the policy's own rollouts.
- `ConstraintClassifier` c_psi(A^k, k, C): predicts the violation cost of the clean chunk under the
  training-time constraint from the noisy chunk; its input gradient is the CG-DP baseline's guidance.
All see only detached tensors, so their losses cannot change the denoiser's gradients.
"""

import torch
from torch import Tensor, nn

from lerobot.policies.diffusion.modeling_diffusion import DiffusionSinusoidalPosEmb


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.Mish(), nn.Linear(hidden, hidden), nn.Mish(),
                         nn.Linear(hidden, out_dim))


class ForcePredictor(nn.Module):
    """MLP on (state features, action) pairs -> normalised contact-force magnitude.

    State features are the normalised `observation.state` (+ `observation.environment_state`) of the
    step the action is issued at; the target is the force measured at the next observation.
    """

    def __init__(self, state_dim: int, action_dim: int, hidden: int):
        super().__init__()
        self.net = _mlp(state_dim + action_dim, hidden, 1)

    def forward(self, state: Tensor, action: Tensor) -> Tensor:
        """state (..., S), action (..., A) -> force (...)."""
        state = state.expand(*action.shape[:-1], state.shape[-1])
        return self.net(torch.cat([state, action], dim=-1)).squeeze(-1)


class ContactForceModel(nn.Module):
    """MLP on (tool position, environment state) -> normalised contact-force magnitude at that moment.

    Trained on every observation step's measured position and force, so the target is a function of
    where the tool is, not a response to what the demonstrator did next: in force-regulated
    demonstrations the commanded height follows the measured force (pressing harder is met by lifting),
    and a transition model fitted to those pairs learns almost no dependence on the command.
    """

    def __init__(self, position_dim: int, env_dim: int, hidden: int):
        super().__init__()
        self.net = _mlp(position_dim + env_dim, hidden, 1)

    def forward(self, position: Tensor, env: Tensor | None) -> Tensor:
        """position (..., P), env (..., E) or None -> force (...)."""
        if env is None:
            return self.net(position).squeeze(-1)
        env = env.expand(*position.shape[:-1], env.shape[-1])
        return self.net(torch.cat([position, env], dim=-1)).squeeze(-1)


class StepForceModel(nn.Module):
    """MLP on (state features, action, tool inputs) -> force one step later, normalised or in units of
    the config's `step_force_scale`.

    The tool inputs (`ForceModels.step_force_inputs`) are the commanded tool offset, the commanded
    minus the measured tool position in the action's normalisation, in units of `OFFSET_SCALE`: a
    position-controlled arm presses with a force that follows it, and its millimetres are all but lost
    in positions normalised over a workspace of metres (0.01 of the normalised range is 1-3 mm of a
    BedBathing TCP target, 2.6 px in PushT); optionally the tool's last displacement and its positions
    in a pushed object's frame (`step_force_motion`, `step_force_frame_dims`).
    On demonstrations the offset also carries the expert's own force regulation, so the model is
    fitted on the policy's rollouts (force_fit.collect_step_pairs), where it predicts the policy's
    executed actions.
    """

    OFFSET_SCALE = 0.01  # normalised action units
    # Positions in an object's frame, in normalised action units: an object's size is a small part of
    # the workspace (PushT's T: about 0.2 of its range), and contact is a sharp function of them, so
    # they are scaled up to the range the MLP resolves.
    FRAME_SCALE = 0.1

    def __init__(self, state_dim: int, action_dim: int, tool_dim: int, hidden: int):
        super().__init__()
        self.net = _mlp(state_dim + action_dim + tool_dim, hidden, 1)

    def forward(self, state: Tensor, action: Tensor, tool: Tensor) -> Tensor:
        """state (..., S), action (..., A), tool inputs (..., T), already scaled -> force (...)."""
        state = state.expand(*action.shape[:-1], state.shape[-1])
        return self.net(torch.cat([state, action, tool], dim=-1)).squeeze(-1)


class ConstraintClassifier(nn.Module):
    """c_psi(A^k, k, C) -> predicted violation cost (>= 0) of the clean chunk."""

    def __init__(self, horizon: int, action_dim: int, context_dim: int, hidden: int):
        super().__init__()
        self.step_embed = nn.Sequential(DiffusionSinusoidalPosEmb(hidden), nn.Linear(hidden, hidden))
        self.net = _mlp(horizon * action_dim + context_dim + hidden, hidden, 1)

    def forward(self, noisy_actions: Tensor, timestep: Tensor, context: Tensor) -> Tensor:
        features = torch.cat(
            [noisy_actions.flatten(1), context.mean(1), self.step_embed(timestep.float())], dim=-1
        )
        return nn.functional.softplus(self.net(features)).squeeze(-1)
