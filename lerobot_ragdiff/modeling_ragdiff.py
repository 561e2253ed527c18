"""RAG-Diff policy: LeRobot's policy interface over a transformer diffusion model steered at inference.

`RagDiffPolicy` keeps what LeRobot's `lerobot-train` / `lerobot-eval` call (`forward`, `select_action`,
`predict_action_chunk`, `reset`, `get_optim_params`) and the observation and action queues; the parts
it hands its model, statistics and observation windows to are:

- `RagDiffModel` (denoiser.py): observation tokenizer, transformer denoiser, noise scheduler;
- `ForceModels` (force_models.py): the force models g_phi and h_phi;
- `Retrieval` (retrieval.py): PrefMem, prompt tokens, stated preferences and the δ rule;
- `Guidance` (guidance.py): each chunk's costs, guardrail and the rules that end a chunk early;
- sampling.py: the one reverse-diffusion loop every sampler mode runs.
"""

from collections import deque

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from .configuration_ragdiff import RagDiffConfig
from .denoiser import RagDiffModel
from .force_models import ForceModels
from .guidance import Guidance
from .heads import ConstraintClassifier
from .keys import OBS_FORCE, OBS_PREFERENCE
from .normalization import PolicyStatistics
from .preferences import Preference
from .retrieval import Retrieval
from .sampling import MODE_TERMS, ChunkGuidance
from .wrapping import load_diffusion_base

# Checkpoint keys of the force models before they had a module of their own (`forces.`): renamed on load.
_FORCE_HEAD_PREFIXES = ("force_head.", "step_force_head.")


def _load_legacy_force_keys(module, state_dict, prefix, *args) -> None:
    for key in [k for k in state_dict if k.startswith(tuple(prefix + p for p in _FORCE_HEAD_PREFIXES))]:
        state_dict[f"{prefix}forces.{key[len(prefix):]}"] = state_dict.pop(key)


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
        super().__init__(config)
        self.config = config
        if config.base_policy_path:
            self.model, dataset_stats = load_diffusion_base(config, dataset_stats)
        else:
            config.validate_features()
            self.model = RagDiffModel(config)
        features = {**config.input_features, **config.output_features}
        self.stats = PolicyStatistics(features, config.normalization_mapping, dataset_stats)
        self.forces = ForceModels(config, self.stats)
        self.cg_classifier = None
        if config.guidance.train_constraint is not None:
            self.cg_classifier = ConstraintClassifier(config.horizon, config.action_feature.shape[0],
                                                      self.model.context_dim, config.aux_hidden_dim)
        self.retrieval = Retrieval(config, self.stats, self.model)
        self.guidance = Guidance(config, self.stats, self.forces, self.cg_classifier)
        self.register_load_state_dict_pre_hook(_load_legacy_force_keys)
        self.reset()

    # --- LeRobot policy interface ----------------------------------------------------------------------
    def get_optim_params(self) -> dict:
        params = [p for p in self.parameters() if p.requires_grad]
        heads = {id(p) for head in (self.forces, self.cg_classifier) if head is not None for p in head.parameters()}
        if self.config.aux_lr is None or not heads:
            return params
        return [{"params": [p for p in params if id(p) not in heads]},
                {"params": [p for p in params if id(p) in heads], "lr": self.config.aux_lr}]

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
        self.retrieval.reset()
        self.guidance.reset()
        self.last_chunk: Tensor | None = None  # the last normalised chunk sampled (B, horizon, A)

    def stack_images(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The batch with its cameras stacked under `observation.images` (..., N, C, H, W), as the model reads them."""
        if not self.config.image_features:
            return batch
        batch = dict(batch)  # shallow copy: adding a key must not modify the caller's dict
        batch[OBS_IMAGES] = torch.stack([batch[key] for key in self.config.image_features], dim=-4)
        return batch

    def queued_window(self) -> dict[str, Tensor]:
        """The observation window held in the queues, (B, n_obs_steps, ...) per key."""
        return {k: torch.stack(list(self._queues[k]), dim=1) for k in self._queues if k != ACTION and self._queues[k]}

    def window(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The normalised observation window a chunk is planned from: the queues' once `select_action` has
        filled them, else the batch itself (an offline batch with a time dimension)."""
        if any(len(q) > 0 for q in self._queues.values()):
            return self.queued_window()
        batch = dict(batch)
        for key in self.config.image_features:
            if batch[key].ndim == 4:
                batch[key] = batch[key].unsqueeze(1)
        return self.stack_images(batch)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """Predict `n_action_steps` actions from the observation window, steered by `config.sampler`.

        Online (queues populated by `select_action`) the window comes from the queues; offline (e.g. a
        dataloader batch with a time dimension) the batch is used directly.
        """
        window = self.window(batch)
        context = self.model.context_tokens(window)  # once per chunk: retrieval key, CG and sampler share it
        guidance = self.chunk_guidance(window, batch.get("task"), context)
        chunk = self.model.sample_chunk(window, guidance, self.config.sampler, noise=noise, context=context)
        self.last_chunk = chunk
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
        batch = self.stack_images(batch)
        self._queues = populate_queues(self._queues, batch)
        actions = self._queues[ACTION]
        if OBS_PREFERENCE in batch and self.config.sampler != "dp":
            if self.retrieval.observe_stated(batch[OBS_PREFERENCE]):
                actions.clear()  # a new statement: replan now, do not finish the old chunk
        if actions and self.guidance.goal_reached(batch):
            actions.clear()  # e.g. the drink is held: its goal would pull the rest of the chunk back
        # h_phi's input this step, built only where a force check reads it (not in dp mode, say).
        state = self.forces.step_force_state(self.queued_window()) if self.guidance.reads_step_state else None
        if actions and self.guidance.force_limit_exceeded(batch, state, actions[0]):
            actions.clear()  # the plan did not keep the limit: plan again from here
        if len(actions) == 0:
            if self.retrieval.stated and self.config.sampler != "dp":
                self.remember_stated()
            actions.extend(self.predict_action_chunk(batch, noise=noise).transpose(0, 1))
        action = actions.popleft()
        if self.guidance.step_guard_limits:  # a chunk planned just now may have set them
            action = self.guidance.step_guard(action, state if state is not None
                                              else self.forces.step_force_state(self.queued_window()))
        return action

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Training loss: the diffusion loss plus the auxiliary heads' losses (on detached inputs)."""
        batch = dict(batch)
        for key in self.config.image_features:
            if self.config.n_obs_steps == 1 and batch[key].ndim == 4:
                batch[key] = batch[key].unsqueeze(1)
        batch = self.stack_images(batch)
        loss, context = self.model.compute_loss(batch, return_context=True)
        info = {"diffusion_loss": loss.item()}
        total = loss
        aux = {"force_loss": (self.forces.force_head, self.forces.force_loss),
               "step_force_loss": (self.forces.step_force_head, self.forces.step_force_loss)}
        for name, (head, head_loss) in aux.items():
            if head is not None and OBS_FORCE in batch:
                value = head_loss(batch)
                total = total + self.config.aux_loss_weight * value
                info[name] = value.item()
        if self.cg_classifier is not None:
            cg_loss = self._classifier_loss(batch, context.detach())
            total = total + self.config.aux_loss_weight * cg_loss
            info["cg_loss"] = cg_loss.item()
        return total, info

    def _classifier_loss(self, batch: dict[str, Tensor], context: Tensor) -> Tensor:
        """c_psi learns the training-time constraint's cost of the clean chunk from its noisy version."""
        clean = batch[ACTION].detach()
        with torch.no_grad():
            state = self.forces.state_features(batch, step=-1)
            step_state = self.forces.step_force_state(batch) if self.forces.step_force_head is not None else None
            labels = self.guidance.costs.cost_fn([Preference.parse(self.config.guidance.train_constraint)]
                                                 * clean.shape[0], state, step_state=step_state)(clean)
        scheduler = self.model.noise_scheduler
        t = torch.randint(0, scheduler.config.num_train_timesteps, (clean.shape[0],), device=clean.device)
        noisy = scheduler.add_noise(clean, torch.randn_like(clean), t)
        # Huber, not MSE: early log-costs are large, and LeRobot clips the gradient norm of all
        # parameters together, so an unbounded classifier gradient would shrink the denoiser's steps.
        return F.smooth_l1_loss(self.cg_classifier(noisy, t, context), torch.log1p(labels))

    # --- guidance inputs for one chunk -------------------------------------------------------------------
    def chunk_guidance(self, window: dict[str, Tensor], tasks: list[str] | None = None,
                       context: Tensor | None = None) -> ChunkGuidance:
        """Everything the sampler needs for this chunk: prompt tokens, the cost J, the guardrail."""
        terms = MODE_TERMS[self.config.sampler]
        if not terms:
            return ChunkGuidance()
        if context is None:
            context = self.model.context_tokens(window)
        retrieved = self.retrieve(window, tasks, context)
        guidance = self.guidance.for_chunk(window, context, None if retrieved is None else retrieved["preferences"],
                                           self.retrieval.stated)
        if "attn" in terms:
            guidance.prompt, guidance.prompt_valid = self.retrieval.prompt(retrieved, context.device)
        return guidance

    # --- memory and run-time preferences (Python API) ----------------------------------------------------
    @property
    def memory(self):
        """The attached PrefMem (loaded from `config.memory.path` / `repo_id` on first use), or None."""
        return self.retrieval.memory

    def attach_memory(self, memory) -> None:
        """Retrieve from `memory` (a PrefMem built with this policy's window encoder)."""
        self.retrieval.attach(memory)

    def retrieve(self, window: dict[str, Tensor], tasks: list[str] | None = None,
                 context: Tensor | None = None) -> dict | None:
        """Query PrefMem with a normalised observation window (or instructions): see `Retrieval.retrieve`."""
        return self.retrieval.retrieve(window, tasks, context)

    @property
    def last_retrieval(self) -> dict | None:
        """What the last chunk retrieved (indices, scores, preferences), or None."""
        return self.retrieval.last

    @torch.no_grad()
    def update_preference(self, preference: Preference | dict | str, env_index: int | None = None) -> dict | None:
        """State a preference at run time.

        It takes priority for the rest of the episode and, with a memory attached, goes through the δ
        rule (`remember_stated`) now and at every later chunk of the episode. Returns the memory's
        update record.
        """
        preference = Preference.parse(preference)
        batch_size = self._queues[OBS_STATE][-1].shape[0] if self._queues[OBS_STATE] else 1
        rows = [env_index] if env_index is not None else list(range(batch_size))
        for i in rows:
            self.retrieval.stated[i] = preference
        return self.remember_stated(rows)

    @torch.no_grad()
    def remember_stated(self, rows: list[int] | None = None) -> dict | None:
        """Write the stated preferences into the memory for the current window (paper §IV-C d): the
        nearest entries' preference is overwritten when their similarity >= `memory.delta`, else a new
        entry is appended from the current window and the last chunk. Called at every chunk while a
        statement is in force, so the preference is remembered in every context it was stated in."""
        rows = sorted(self.retrieval.stated) if rows is None else rows
        if not self.retrieval.can_remember(rows) or not self._queues[OBS_STATE]:
            return None
        window = self.queued_window()
        if self.last_chunk is None:
            # A statement before the episode's first chunk: the entry's snippet is drawn on a forked random
            # stream, so the episode's own chunks get the same noise as without a memory (every mode then
            # samples an episode from the same noise: common random numbers).
            device = window[OBS_STATE].device
            with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
                self.last_chunk = self.model.sample_chunk(window, ChunkGuidance(), "dp")
        return self.retrieval.remember_stated(window, self.last_chunk, rows)
