"""Guidance assembly: what the sampler's one loop (sampling.py) is given for each action chunk.

- `ChunkCosts` builds the cost J of a chunk (eq. 12, physical units) and the hard guardrail from the
  chunk's preferences and the force models.
- `Guidance` decides each chunk's preferences (retrieved, configured, stated; retrieved choices moved
  to the current scene, reached goals dropped), assembles its `ChunkGuidance`, and keeps the rules that
  end a chunk early (a guided goal reached, a force limit exceeded) and the per-step guardrail.
"""

import dataclasses
import math

import torch
from torch import Tensor, nn

from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from .configuration_ragdiff import VALUE_TERMS, RagDiffConfig
from .constraints import avoid_sdf, preference_cost
from .force_models import ForceModels, position_dims
from .keys import OBS_FORCE
from .normalization import PolicyStatistics
from .preferences import Preference
from .sampling import MODE_TERMS, ChunkGuidance, input_gradient


class ChunkCosts:
    """Cost and guardrail builders for one chunk's preferences, in physical units."""

    def __init__(self, config: RagDiffConfig, stats: PolicyStatistics, forces: ForceModels):
        self.config, self.stats, self.forces = config, stats, forces

    def cost_fn(self, preferences: list[Preference | None], state: Tensor, only: str | None = None,
                step_state: Tensor | None = None):
        """J(normalised clean chunk) per sample, in physical units (eq. 12), for one chunk's preferences,
        given the normalised state features and h_phi's state input (`ForceModels.step_force_state`, read
        where `value_force_model` is h_phi; by default the state features, which it is without
        `step_force_motion`); `only` keeps one of its terms (VALUE_TERMS), lambda_i J_i."""
        g, n_past = self.config.guidance, self.config.n_obs_steps - 1
        lambdas = {f"lambda_{t}": getattr(g, f"lambda_{t}") if only in (None, t) else 0.0 for t in VALUE_TERMS}
        head, force_fn = ((self.forces.step_force_head, self.forces.chunk_step_force) if g.value_force_model == "h_phi"
                          else (self.forces.force_head, self.forces.chunk_force))
        if g.value_force_model == "h_phi" and step_state is not None:
            state = step_state
        cost_settings = dict(lambdas, margin=g.margin, force_floor=g.force_floor)

        def positions_of(pref: Preference, actions: Tensor) -> Tensor:
            dim = (pref.regions[0].dim if pref.regions else len(pref.goal) if pref.goal else actions.shape[-1])
            return actions[..., position_dims(self.config, dim)]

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

    def guard_fn(self, preferences: list[Preference | None], state: Tensor):
        """Hard guardrail: project each action out of avoid regions (Newton steps on the SDF) and back
        under the force limit where g_phi predicts a violation (Newton steps on g_phi, each at most
        `guard_max_step` long: g_phi is a learned model, and where it is flat a full Newton step leaves
        the data by metres)."""
        g, n_past = self.config.guidance, self.config.n_obs_steps - 1

        def guard(chunk: Tensor) -> Tensor:
            out = []
            for i, pref in enumerate(preferences):
                a_norm = chunk[i : i + 1].clone()
                if pref is not None and pref.force_threshold and self.forces.force_head is not None \
                        and not g.guard_each_step:  # with it the force projection is per executed step
                    force = self.forces.chunk_force(state[i : i + 1, None, :].clone())
                    a_norm = self.forces.project_under_limit(force, a_norm, pref.force_threshold)
                actions = self.stats.unnormalize(a_norm, ACTION)
                if pref is not None and pref.regions:
                    dims = position_dims(self.config, pref.regions[0].dim)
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


def flag_set(env_state: Tensor, sample: int, dim: int) -> bool:
    """A `choice_done` flag of the physical environment state counts as set from 0.5 up."""
    return float(env_state[sample, dim]) >= 0.5


class Guidance:
    """Each chunk's guidance inputs and the episode's rules for ending a chunk early.

    State kept between chunks of an episode (cleared by `reset`): the goals the current chunk guides to
    that a `choice_done` flag ends, the force limits that guided it (replanning), and the limits each
    executed action is projected under (`guard_each_step`).
    """

    def __init__(self, config: RagDiffConfig, stats: PolicyStatistics, forces: ForceModels,
                 cg_classifier: nn.Module | None = None):
        self.config, self.stats, self.forces = config, stats, forces
        self.costs = ChunkCosts(config, stats, forces)
        self.cg_classifier = cg_classifier
        self.reset()

    def reset(self) -> None:
        self.goals_until_done: list[tuple[int, int]] = []  # (sample, choice_done dim) the chunk guides to
        self.guiding_force_limits: list[tuple[int, float]] = []  # (sample, limit) the chunk was guided by
        self.step_guard_limits: list[tuple[int, float]] = []  # (sample, limit) each executed action keeps

    def for_chunk(self, window: dict[str, Tensor], context: Tensor, retrieved: list[Preference | None] | None,
                  stated: dict[int, Preference]) -> ChunkGuidance:
        """The costs, guardrail and CG classifier of one chunk of `config.sampler` (its prompt tokens are
        retrieval's), from the normalised window, its context tokens, the retrieved entries' preferences
        (None without a memory) and the preferences stated per sample, which take priority."""
        mode, g = self.config.sampler, self.config.guidance
        terms = MODE_TERMS[mode]
        guidance = ChunkGuidance()
        if not terms:
            return guidance
        batch = window[OBS_STATE].shape[0]
        preferences: list[Preference | None] = [None] * batch
        if retrieved is not None:
            preferences = self.in_current_scene(list(retrieved), window)
        if g.preference is not None:
            fixed = Preference.parse(g.preference)
            preferences = [fixed if p is None else p.merged_with(fixed) for p in preferences]
        for i, pref in stated.items():  # an explicit statement takes priority
            if i < batch:
                preferences[i] = pref if preferences[i] is None else preferences[i].merged_with(pref)
        preferences = self.without_reached_goals(preferences, window)
        self.goals_until_done = self.goals_with_done_flag(preferences) if terms & {"value", "sr"} else []
        limits = [(i, p.force_threshold) for i, p in enumerate(preferences)  # a region-only preference: None
                  if p is not None and p.force_threshold is not None and 0 < p.force_threshold < math.inf]
        replans = "value" in terms and (g.replan_on_force or g.replan_on_predicted_force)
        each_step = "guard" in terms and g.guard_each_step
        for name, used in (("replan_on_predicted_force", replans and g.replan_on_predicted_force),
                           ("guard_each_step", each_step),
                           ("value_force_model", "value" in terms and g.value_force_model == "h_phi")):
            if used and self.forces.step_force_head is None:
                raise ValueError(f"`guidance.{name}` needs a step force model h_phi, which this checkpoint "
                                 "lacks; add one with `lerobot-ragdiff-fit-force --rollouts=N`.")
        self.guiding_force_limits = limits if replans else []
        self.step_guard_limits = limits if each_step else []
        if any(p is not None and not p.is_empty for p in preferences):
            state = self.forces.state_features(window)
            step_state = self.forces.step_force_state(window) if self.forces.step_force_head is not None else None
            guidance.cost_fn = self.costs.cost_fn(preferences, state, step_state=step_state)
            if g.value_term_weights:
                guidance.term_cost_fns = {t: self.costs.cost_fn(preferences, state, only=t, step_state=step_state)
                                          for t in VALUE_TERMS}
            guidance.guard_fn = self.costs.guard_fn(preferences, state)
        if "cg" in terms and self.cg_classifier is not None:
            guidance.classifier_fn = lambda x, t: self.cg_classifier(x, t, context)
        return guidance

    # --- choices and goals ----------------------------------------------------------------------------
    def in_current_scene(self, preferences: list[Preference | None], window: dict[str, Tensor]) -> list:
        """Retrieved preferences with a discrete choice -> goals at the chosen object's current position
        (`guidance.choice_targets`); the remembered scene's goal and regions do not apply here."""
        targets = self.config.guidance.choice_targets
        if not targets or OBS_ENV_STATE not in window:
            return preferences
        env_state = self.current(window, OBS_ENV_STATE)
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

    def without_reached_goals(self, preferences: list[Preference | None], window: dict[str, Tensor]) -> list:
        """Preferences whose choice is done (`guidance.choice_done`, e.g. the drink is held) lose their
        goal: it said where to reach, and pulling back to it would keep the arm from going on (lifting)."""
        if not self.config.guidance.choice_done or OBS_ENV_STATE not in window:
            return preferences
        env_state = self.current(window, OBS_ENV_STATE)
        out = []
        for i, pref in enumerate(preferences):
            dim = self._choice_done_dim(pref)
            if dim is not None and dim >= env_state.shape[-1]:
                raise ValueError(f"guidance.choice_done[{pref.choice}] = {dim} is out of range for a "
                                 f"{env_state.shape[-1]}-dim observation.environment_state")
            if dim is not None and pref.goal is not None and flag_set(env_state, i, dim):
                pref = dataclasses.replace(pref, goal=None)
            out.append(pref)
        return out

    def _choice_done_dim(self, pref: Preference | None) -> int | None:
        """The environment-state dim that says `pref`'s choice is achieved (`guidance.choice_done`)."""
        done = self.config.guidance.choice_done
        return done.get(str(pref.choice)) if done and pref is not None and pref.choice is not None else None

    def goals_with_done_flag(self, preferences: list[Preference | None]) -> list[tuple[int, int]]:
        """(sample, environment-state dim) of each goal that `guidance.choice_done` will end."""
        return [(i, dim) for i, p in enumerate(preferences)
                if p is not None and p.goal is not None and (dim := self._choice_done_dim(p)) is not None]

    # --- ending a chunk early, and the per-step guardrail -----------------------------------------------
    def goal_reached(self, batch: dict[str, Tensor]) -> bool:
        """Whether a goal the current chunk was guided to is now reached (its choice_done flag is set)."""
        if not self.goals_until_done or OBS_ENV_STATE not in batch:
            return False
        env_state = self.current(batch, OBS_ENV_STATE)
        return any(flag_set(env_state, i, dim) for i, dim in self.goals_until_done if i < env_state.shape[0])

    @property
    def reads_step_state(self) -> bool:
        """Whether the next action's checks read h_phi's state input (a force check is in force)."""
        return bool(self.step_guard_limits or (self.guiding_force_limits
                                               and self.config.guidance.replan_on_predicted_force))

    def force_limit_exceeded(self, batch: dict[str, Tensor], state: Tensor | None, next_action: Tensor) -> bool:
        """Whether a sample's measured force is over the limit that guided its current chunk
        (`guidance.replan_on_force`), or h_phi predicts, from its current state input `state` (B, F), that
        the next planned normalised action (B, A) will press over `replan_force_fraction` of it
        (`guidance.replan_on_predicted_force`)."""
        g = self.config.guidance
        if not self.guiding_force_limits:
            return False
        if g.replan_on_force and OBS_FORCE in batch:
            force = self.current(batch, OBS_FORCE)
            if any(float(force[i].max()) > limit for i, limit in self.guiding_force_limits if i < len(force)):
                return True
        if g.replan_on_predicted_force:
            force = self.forces.step_force(state)(next_action)
            return any(float(force[i]) > limit * g.replan_force_fraction
                       for i, limit in self.guiding_force_limits if i < len(force))
        return False

    def step_guard(self, action: Tensor, state: Tensor) -> Tensor:
        """The per-step guardrail (`guidance.guard_each_step`): each sample's normalised action (B, A)
        projected under its limit by h_phi, given h_phi's current state input (B, F)."""
        out = action.clone()
        for i, limit in self.step_guard_limits:
            if i < len(action):
                force = self.forces.step_force(state[i : i + 1])
                out[i : i + 1] = self.forces.project_under_limit(force, action[i : i + 1], limit)
        return out

    def current(self, obs: dict[str, Tensor], key: str) -> Tensor:
        """The latest `key` of a window (B, T, D) or a step (B, D), in physical units (B, D)."""
        value = obs[key]
        return self.stats.unnormalize(value[:, -1] if value.ndim == 3 else value, key)
