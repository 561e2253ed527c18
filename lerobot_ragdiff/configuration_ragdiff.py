"""Configuration of the RAG-Diff policy: LeRobot's DiffusionConfig plus the transformer denoiser's knobs.

Every Diffusion Policy knob (`n_obs_steps`, `horizon`, `n_action_steps`, noise scheduler, inference
steps, vision backbone, crop, normalisation, ...) keeps the meaning it has in LeRobot's `diffusion`
policy. The U-Net knobs of the parent (`down_dims`, `kernel_size`, `n_groups`,
`use_film_scale_modulation`) are unused: the denoiser here is a cross-attention transformer.
"""

import math
from dataclasses import dataclass, field

import draccus

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

from .constraints import SCHEDULES

OBS_TOKEN_LAYOUTS = ("per_modality", "per_step")
# Every baseline of the paper is a mode of the one sampler (see sampling.py):
# dp = plain DP, cg = classifier guidance (CG-DP), sr = sample-and-rank, iatten = I-Atten only,
# value = value guidance only (V-DP), ragdiff = I-Atten + value, ragdiff_guard = ragdiff + hard guardrail.
SAMPLERS = ("dp", "cg", "sr", "iatten", "value", "ragdiff", "ragdiff_guard")
FORCE_MODELS = ("transition", "contact")
VALUE_TERMS = ("force", "afford", "goal")  # the value functions of eq. 12
VALUE_FORCE_MODELS = ("g_phi", "h_phi")  # what value guidance's force term differentiates
ENCODERS = ("policy", "clip", "siglip")
INDEX_KINDS = ("auto", "exact", "faiss")
FORCE_LIMIT_RULES = ("nearest", "strictest")


@dataclass
class GuidanceConfig:
    """Guidance scales and schedules of the sampler (sampling.py): w(k) = scale * schedule(k); see
    constraints.schedule_weight.

    Args:
        attn_scale / attn_schedule / attn_window: I-Atten CFG weight w_attn(k).
        value_scale / value_schedule / value_window: value-guidance weight w_value(k); with eq. 13 the
            clean-chunk estimate moves by -w_value * grad J (in normalised action units) per step.
        lambda_force / lambda_afford / lambda_goal: weights of the value functions (eq. 12).
        margin: safety margin m of the afford cost (eq. 10), in action units.
        force_floor: None (default), or a force (the env's unit) under the user's limit that value
            guidance also holds predicted contact forces above (our addition, not the paper's): where a
            chunk step's predicted force lies between half the floor and the floor, the force term
            costs the shortfall squared, so a wiping tool kept under the limit keeps pressing instead of
            lifting off. Steps predicted out of contact are left alone.
        grad_clip: per-sample norm bound of grad J (normalised action units), so no scale produces NaN.
        value_term_weights: None (default): grad J is clipped as a whole. A mapping {"force": w_F,
            "afford": w_A, "goal": w_G} (terms not named weigh 1): each term's gradient, of lambda_i J_i,
            is clipped to `grad_clip` on its own and weighted w_i, and the sum is clipped again. The
            terms' gradients differ by orders of magnitude (a force violation's by tens to a hundred in
            normalised units, a region's by far less), so under one clip the largest sets the direction
            whatever the lambdas say; with this the weights set the terms' step lengths.
        cg_scale / cg_schedule: classifier-guidance weight (CG-DP baseline).
        sr_samples: number of chunks sampled in one batch by sample-and-rank.
        position_dims: indices of the action dimensions that are positions (the coordinates regions and
            goals live in). None: the first `dim` action dimensions, `dim` from the region or goal.
        guard_iters: projection iterations of the hard guardrail.
        guard_max_step: the most one iteration of the guardrail's force projection moves an action, in
            normalised action units (0.01 is about 3 mm of a caregiving TCP target, 2.6 px in PushT).
        guard_force_fraction: the guardrail's force projection stops once the force model predicts this
            fraction of the limit or less (1, the default: the limit itself). Below 1 it leaves a margin
            for the model's error: a violation the guardrail misses is one the model under-predicts.
        value_force_model: the force model value guidance's force term differentiates: "g_phi" (the
            default, `force_model`) or "h_phi", the step force model (`step_force_model`) applied to
            each step of the chunk from the current observation, with step tau's tool taken to be at
            step tau-1's commanded position (it tracks its targets). Needs a checkpoint with h_phi.
        replan_force_fraction: `replan_on_predicted_force` replans where h_phi predicts more than this
            fraction of the limit (1, the default: the limit itself), the same margin for the replan.
        preference: a `Preference` (a mapping; JSON on the CLI) stated from the start of every episode (a CLI shortcut for
            `policy.update_preference`); it takes priority over retrieved preferences.
        preference_codec: decoder of `observation.preference` ("auto" picks by vector size; see
            preference_codecs.py).
        train_constraint: the `Preference` (a mapping; JSON on the CLI) the CG classifier is trained for (the training-time
            constraint); None: no classifier is trained and `sampler=cg` is unavailable.
        choice_targets: scene-relative goals for preferences with a discrete `choice`: choice c means
            "the object at `observation.environment_state` dims choice_targets[c]", read from the current
            observation. A retrieved "the juice box" then guides towards where the juice box is now,
            not where it stood in the remembered demonstration (whose goal and regions are dropped).
            E.g. DrinkFetching: {"0": [0, 1, 2], "1": [3, 4, 5]} (the can's and the juice box's positions).
        choice_done: when a choice is achieved: choice c is done once `observation.environment_state`
            dim choice_done[c] is >= 0.5. From then on a preference with that choice keeps its force
            limit and regions but drops its goal, since a goal says where to reach, not where to stay
            (DrinkFetching: {"0": 6, "1": 7}, the held flags; a goal at the drink would hold it down).
            A chunk guided to such a goal is replanned at the step the flag is set.
        replan_on_force: False (default): a chunk's actions run open-loop. True: in the value-guided
            modes a chunk is replanned at the step the measured `observation.force` exceeds the force
            limit that guided it, rather than pressing on with actions planned before the excess.
            g_phi's error bounds how well a plan keeps the limit; this acts on what is measured.
        replan_on_predicted_force: False (default). True: the value-guided modes also replan at the
            step the step force model h_phi (`step_force_model`) predicts that the next planned action,
            from the current observation, will press over the limit that guided the chunk: before the
            excess, not after it, which replanning at a measured excess cannot be (the sponge
            overshoots as it lands). Needs a checkpoint with h_phi (`lerobot-ragdiff-fit-force
            --rollouts`).
        guard_each_step: False (default): the guardrail projects the sampled chunk under g_phi's force
            limit. True: it projects each action as it is executed instead, under the step force model
            h_phi (`step_force_model`) given the current observation, the measured tool position
            included; the avoid-region projection stays on the chunk. Needs a checkpoint with h_phi
            (`lerobot-ragdiff-fit-force --rollouts`).
    """

    attn_scale: float = 1.0
    attn_schedule: str = "cosine_early"
    attn_window: tuple[float, float] = (0.0, 1.0)
    value_scale: float = 0.3
    value_schedule: str = "linear_late"
    value_window: tuple[float, float] = (0.0, 1.0)
    lambda_force: float = 1.0
    lambda_afford: float = 1.0
    lambda_goal: float = 1.0
    margin: float = 0.0
    force_floor: float | None = None
    grad_clip: float = 1.0
    value_term_weights: dict | None = None
    cg_scale: float = 1.0
    cg_schedule: str = "constant"
    sr_samples: int = 8
    position_dims: tuple[int, ...] | None = None
    guard_iters: int = 5
    guard_max_step: float = 0.01
    guard_force_fraction: float = 1.0
    replan_force_fraction: float = 1.0
    value_force_model: str = "g_phi"
    train_constraint: dict | None = None
    preference_codec: str = "auto"
    preference: dict | None = None
    choice_targets: dict | None = None
    choice_done: dict | None = None
    replan_on_force: bool = False
    replan_on_predicted_force: bool = False
    guard_each_step: bool = False

    def validate(self) -> None:
        for name in ("attn_schedule", "value_schedule", "cg_schedule"):
            if getattr(self, name) not in SCHEDULES:
                raise ValueError(f"`guidance.{name}` must be one of {SCHEDULES}. Got {getattr(self, name)!r}.")
        for name in ("attn_scale", "value_scale", "lambda_force", "lambda_afford", "lambda_goal", "margin",
                     "cg_scale"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or value != value or abs(value) == float("inf"):
                raise ValueError(f"`guidance.{name}` must be a finite number. Got {value!r}.")
            if name != "attn_scale" and value < 0:
                raise ValueError(f"`guidance.{name}` must be >= 0. Got {value}.")
        for term, weight in (self.value_term_weights or {}).items():
            if term not in VALUE_TERMS or isinstance(weight, bool) or not isinstance(weight, (int, float)) \
                    or not 0 <= weight < float("inf"):
                raise ValueError(f"`guidance.value_term_weights` maps terms {VALUE_TERMS} to finite weights >= 0. "
                                 f"Got {term!r}: {weight!r}.")
        if self.force_floor is not None and (isinstance(self.force_floor, bool) or not isinstance(
                self.force_floor, (int, float)) or not 0 < self.force_floor < float("inf")):
            raise ValueError(f"`guidance.force_floor` must be a positive, finite force (or None). "
                             f"Got {self.force_floor!r}.")
        if not self.grad_clip > 0:
            raise ValueError(f"`guidance.grad_clip` must be > 0. Got {self.grad_clip}.")
        if self.sr_samples < 1:
            raise ValueError(f"`guidance.sr_samples` must be >= 1. Got {self.sr_samples}.")
        if not (isinstance(self.guard_max_step, (int, float)) and 0 < self.guard_max_step < float("inf")):
            raise ValueError(f"`guidance.guard_max_step` must be a positive, finite number. Got {self.guard_max_step!r}.")
        for name in ("guard_force_fraction", "replan_force_fraction"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value <= 1:
                raise ValueError(f"`guidance.{name}` must be a number in (0, 1]. Got {value!r}.")
        if self.guard_iters < 1:
            raise ValueError(f"`guidance.guard_iters` must be >= 1. Got {self.guard_iters}.")
        for name in ("attn_window", "value_window"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi <= 1.0:
                raise ValueError(f"`guidance.{name}` must satisfy 0 <= start <= end <= 1. Got {(lo, hi)}.")
        for choice, dims in (self.choice_targets or {}).items():
            if not str(choice).isdigit() or not isinstance(dims, (list, tuple)) or not dims or \
                    any(isinstance(d, bool) or not isinstance(d, int) or d < 0 for d in dims):
                raise ValueError("`guidance.choice_targets` maps a choice (a non-negative integer) to a non-empty "
                                 f"list of environment-state indices. Got {choice!r}: {dims!r}.")
        if self.choice_targets:  # JSON keys are strings; so are Python callers' after this
            self.choice_targets = {str(k): list(v) for k, v in self.choice_targets.items()}
        for choice, dim in (self.choice_done or {}).items():
            if not str(choice).isdigit() or isinstance(dim, bool) or not isinstance(dim, int) or dim < 0:
                raise ValueError("`guidance.choice_done` maps a choice (a non-negative integer) to one "
                                 f"environment-state index. Got {choice!r}: {dim!r}.")
        if self.choice_done:
            self.choice_done = {str(k): v for k, v in self.choice_done.items()}
        if self.value_force_model not in VALUE_FORCE_MODELS:
            raise ValueError(f"`guidance.value_force_model` must be one of {VALUE_FORCE_MODELS}. "
                             f"Got {self.value_force_model!r}.")
        for name in ("replan_on_force", "replan_on_predicted_force", "guard_each_step"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"`guidance.{name}` must be true or false. Got {getattr(self, name)!r}.")
        from .preferences import Preference

        for name in ("train_constraint", "preference"):
            if getattr(self, name) is not None:
                try:
                    Preference.parse(getattr(self, name))
                except ValueError as err:
                    raise ValueError(f"`guidance.{name}` is not a valid preference: {err}") from err


@dataclass
class MemoryConfig:
    """Where PrefMem lives and how it is queried (memory/).

    Args:
        path: local folder of a memory (written by `lerobot-ragdiff-memory build`).
        repo_id / revision: a memory on the Hub (a dataset repo); used when `path` is unset.
        encoder: "policy" (the frozen base's own observation encoder; offline default), "clip" or
            "siglip" (through transformers; `encoder_name` is any Hub id or local path).
        text_encoder: Hub id or local path of a text encoder for language instructions (the `task`
            string); None: the image-text encoder's own text tower when `encoder` is clip/siglip.
        top_n: number of entries retrieved per query (their snippets become prompt tokens).
        delta: similarity threshold of the update rule: a stated preference overwrites the nearest
            entries' preference when their similarity >= delta, else a new entry is appended.
        ood_threshold: below this top similarity, I-Atten is skipped (retrieval judged out of distribution).
        force_limit_from: which retrieved force limit guides when nothing is stated: "nearest" (the
            nearest entry's, as the paper) or "strictest" (the lowest among the `top_n` retrieved: a
            limit the user lowered in a nearby context is kept even where another entry is nearer).
        index: "exact" cosine search, "faiss" (HNSW), or "auto" (FAISS above `faiss_min_entries`).
        persist_updates: write preference updates back to `path` (atomically) as they happen.
    """

    path: str | None = None
    repo_id: str | None = None
    revision: str | None = None
    encoder: str = "policy"
    encoder_name: str | None = None
    text_encoder: str | None = None
    top_n: int = 1
    delta: float = 0.9
    ood_threshold: float = 0.0
    force_limit_from: str = "nearest"
    index: str = "auto"
    faiss_min_entries: int = 20_000
    persist_updates: bool = False

    def validate(self) -> None:
        if self.encoder not in ENCODERS:
            raise ValueError(f"`memory.encoder` must be one of {ENCODERS}. Got {self.encoder!r}.")
        if self.encoder != "policy" and not self.encoder_name:
            raise ValueError(f"`memory.encoder={self.encoder}` needs `memory.encoder_name` (Hub id or path).")
        if self.top_n < 1:
            raise ValueError(f"`memory.top_n` must be >= 1. Got {self.top_n}.")
        if not -1.0 <= self.delta <= 1.0:
            raise ValueError(f"`memory.delta` is a cosine similarity in [-1, 1]. Got {self.delta}.")
        if not -1.0 <= self.ood_threshold <= 1.0:
            raise ValueError(f"`memory.ood_threshold` is a cosine similarity in [-1, 1]. Got {self.ood_threshold}.")
        if self.force_limit_from not in FORCE_LIMIT_RULES:
            raise ValueError(f"`memory.force_limit_from` must be one of {FORCE_LIMIT_RULES}. Got {self.force_limit_from!r}.")
        if self.index not in INDEX_KINDS:
            raise ValueError(f"`memory.index` must be one of {INDEX_KINDS}. Got {self.index!r}.")

    @property
    def source(self) -> str | None:
        return self.path or self.repo_id


USE_EMA_REMOVED = (
    "`policy.use_ema` was removed: train with LeRobot's EMA, `lerobot-train --ema.type=warmup` (the same "
    "warm-up, `--ema.power=0.75 --ema.max_decay=0.9999` by default), and evaluate the checkpoint's "
    "`pretrained_model_ema/` folder, which holds the averaged weights.")


class RemovedEmaSetting:
    """The type of `use_ema`, `ema_power` and `ema_max_decay`, removed with the project's own EMA.

    Checkpoints saved before the removal hold them at their defaults (`false`, 0.75, 0.9999): those are read
    as unset, so the checkpoints load. Any other value (`--policy.use_ema=true`, a checkpoint trained with
    it, another warm-up) is refused naming LeRobot's `--ema.type` (draccus gives a flag's and a file's value
    alike; an error in `__post_init__` would reach the CLI only as "Couldn't instantiate").
    """

    OLD_DEFAULTS = (False, 0.75, 0.9999)


def _decode_removed_ema_setting(value, path):
    if isinstance(value, str) or not any(value is d or (type(d) is float and value == d)
                                         for d in RemovedEmaSetting.OLD_DEFAULTS):
        raise ValueError(USE_EMA_REMOVED)
    return None


draccus.decode.register(RemovedEmaSetting, _decode_removed_ema_setting)


@PreTrainedConfig.register_subclass("ragdiff")
@dataclass
class RagDiffConfig(DiffusionConfig):
    """Configuration class for RagDiffPolicy.

    Args (beyond DiffusionConfig's):
        d_model: Hidden width of the transformer (token dimension d).
        n_layers: Number of decoder blocks (self-attention over action tokens, cross-attention to the
            context memory, MLP).
        n_heads: Attention heads; must divide `d_model`.
        dim_feedforward: Hidden width of each block's MLP.
        dropout: Dropout in attention and MLP (training only).
        causal_attn: Whether each action token attends only to itself and earlier action tokens, as in
            Chi et al.'s transformer diffusion policy.
        obs_token_layout: How observations become context tokens. "per_modality": one token per
            observation step and modality (state, environment state, each camera), so T_c = n_obs_steps x
            n_modalities; "per_step": the modalities of one step are concatenated into one token, T_c =
            n_obs_steps.
        obs_encoder_layers: Transformer encoder layers (self-attention over the context tokens, then an
            MLP; the width, heads and dropout above) between the token embeddings and the denoiser's
            cross-attention, like Chi et al.'s `n_cond_layers`. 0 (default): the context tokens are the
            linear embeddings themselves (with "per_modality" tokens the denoiser's cross-attention
            and MLPs are then the only place where state and environment state meet).
        prompt_training: Fraction of training samples whose cross-attention memory also holds prompt
            tokens P, built exactly as I-Atten builds them from a retrieved snippet, from the batch's
            most similar sample of another episode (cosine of the mean context tokens). 0 (default): the
            base never sees prompts in training and I-Atten is training-free, as in the paper; > 0: the
            base learns to read a neighbouring demonstration's window and chunk as a hint, so retrieved
            snippets are not out of distribution at inference.
        force_head: Train the force model g_phi of the force value function when the dataset has
            `observation.force`.
        force_model: What g_phi is. "transition" (default): the force
            measured one step after action a_t in state s_t, from (s_t, a_t), evaluated on every chunk
            step with the current state. "contact": the force with the tool at position x in the scene
            (`observation.environment_state`), learned from each observation's measured position and
            force, and evaluated at the positions the chunk commands (action dimensions
            `guidance.position_dims`, by default the first len(force_position_dims)). Use it where
            actions are position targets that the tool tracks, and the force follows from where the
            tool is (a compliant tool pressed against a surface).
        force_position_dims: For force_model="contact": the `observation.state` dimensions holding the
            tool position that those action dimensions command, in order (the caregiving TCP: [0, 1, 2]).
        force_anchor_dims: For force_model="contact": None (default): g_phi reads the tool position and
            the whole `observation.environment_state`. A list of environment-state indices, one point
            (len(force_position_dims) indices) after another: g_phi reads the tool position relative to
            each of these scene points instead (ShelfCleaning: the shelf origin, [0, 1, 2]), so a surface
            that moves from one episode to the next is at the same input wherever it stands.
        step_force_model: Also keep a step force model h_phi(s_t, a_t) -> f_{t+1} for replanning before
            a predicted excess and the per-step guardrail (`guidance.replan_on_predicted_force`,
            `guidance.guard_each_step`), reading the commanded tool offset a_t - x_t
            (`force_position_dims`) as an input of its own. `lerobot-ragdiff-fit-force --rollouts=N`
            adds it to a trained checkpoint, fitted on N rollouts of the policy itself (fitted on
            demonstrations it learns the expert's force regulation, not the policy's). True at training
            time fits it beside the denoiser on the demonstrations.
        step_force_scale: The force (physical units) that an output of 1 of h_phi stands for; None
            (default): h_phi predicts the force in the policy's `observation.force` normalisation.
            `lerobot-ragdiff-fit-force --rollouts` sets it to the force cap (or the rollouts' highest
            force): a DAgger base's statistics span its rollouts' force spikes, orders of magnitude
            above the users' limits, and in that normalisation h_phi's fitting error can exceed the
            limits it is read against.
        step_force_motion: h_phi also reads the tool's displacement over the last control step (its
            `force_position_dims` in the window's last two observations; needs n_obs_steps >= 2). A
            PD-driven tool's speed, which the force of its push follows, is not in one observation: PushT's
            agent is a kinematic body under a PD controller, and the T it pushes keeps no velocity, so the
            contact force is about the T's mass times the agent's speed over a physics step.
        step_force_frame_dims: `observation.environment_state` indices of keypoints of the planar object
            the tool pushes, an (x, y) pair per point, at least two points, in the tool position's units;
            h_phi also reads the tool's measured and commanded positions (and with `step_force_motion` its
            displacement) in that object's frame: the origin the points' mean, the x axis from the first
            point to the second. Only for a planar tool (two `force_position_dims`). Where the contact is
            is a function of the tool's position relative to the object, which an MLP on world positions
            resolves poorly.
        aux_lr: Learning rate of the auxiliary heads (g_phi, c_psi), a parameter group of their own;
            None (default): the policy's `optimizer_lr`. At the denoiser's rate a contact model can stay
            nearly flat where the force rises steeply at a surface.
        aux_hidden_dim: Hidden width of the auxiliary heads' MLPs (g_phi, h_phi, c_psi). Experimental: no
            recipe, test or doc changes it from the default.
        aux_loss_weight: Weight of the auxiliary heads' losses beside the denoiser's in the training loss.
            Experimental: no recipe, test or doc changes it from the default.
        use_ema, ema_power, ema_max_decay: Removed; LeRobot's own EMA replaces them: `lerobot-train
            --ema.type=warmup` averages the weights with Chi et al.'s warm-up and writes them to each
            checkpoint's `pretrained_model_ema/`, the folder to evaluate.
    """

    # LeRobot's diffusion mapping leaves `observation.environment_state` un-normalised (no ENV entry);
    # the transformer's linear token embeddings want it in [-1, 1] like the state.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    # Horizon defaults of Chi et al.'s transformer variant, not the U-Net's 64/32.
    horizon: int = 16
    n_action_steps: int = 8
    # The U-Net's downsampling stages: unused by the transformer (empty so the parent's
    # horizon-divisibility check does not apply).
    down_dims: tuple[int, ...] = ()

    # Transformer denoiser.
    d_model: int = 256
    n_layers: int = 4
    n_heads: int = 4
    dim_feedforward: int = 1024
    dropout: float = 0.1
    causal_attn: bool = True
    obs_token_layout: str = "per_modality"
    obs_encoder_layers: int = 0
    prompt_training: float = 0.0

    # Inference-time steering (the frozen base is unchanged by these).
    sampler: str = "dp"
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)

    # Auxiliary heads, trained on detached inputs so they cannot change the denoiser.
    force_head: bool = True
    force_model: str = "transition"
    step_force_model: bool = False
    step_force_scale: float | None = None
    step_force_motion: bool = False
    step_force_frame_dims: tuple[int, ...] | None = None
    force_position_dims: tuple[int, ...] | None = None
    force_anchor_dims: tuple[int, ...] | None = None
    aux_hidden_dim: int = 256
    aux_loss_weight: float = 1.0
    aux_lr: float | None = None

    # Removed with the project's own EMA (LeRobot's `--ema.type` replaces it): kept so that passing them
    # names the replacement and that checkpoints saved before still load.
    use_ema: RemovedEmaSetting | None = None
    ema_power: RemovedEmaSetting | None = None
    ema_max_decay: RemovedEmaSetting | None = None

    # Wrap a LeRobot `diffusion` (U-Net) checkpoint as the frozen base instead of the transformer.
    base_policy_path: str | None = None

    # Transformer presets (Chi et al. use AdamW with a higher lr than the U-Net).
    optimizer_lr: float = 1e-4
    optimizer_weight_decay: float = 1e-3

    def __post_init__(self):
        super().__post_init__()
        sizes = {name: 1 for name in ("d_model", "n_layers", "n_heads", "dim_feedforward", "n_obs_steps", "horizon",
                                      "n_action_steps", "num_train_timesteps")} | {"obs_encoder_layers": 0}
        for name, least in sizes.items():
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < least:
                kind = "positive" if least else "non-negative"
                raise ValueError(f"`{name}` must be a {kind} integer. Got {value!r}.")
        if self.d_model % self.n_heads != 0:
            raise ValueError(
                f"`d_model` ({self.d_model}) must be divisible by `n_heads` ({self.n_heads})."
            )
        if (self.d_model // self.n_heads) % 2 != 0:
            raise ValueError(
                f"`d_model // n_heads` must be even (got {self.d_model}//{self.n_heads}); "
                "choose `d_model` and `n_heads` accordingly."
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"`dropout` must be in [0, 1). Got {self.dropout}.")
        if self.obs_token_layout not in OBS_TOKEN_LAYOUTS:
            raise ValueError(
                f"`obs_token_layout` must be one of {OBS_TOKEN_LAYOUTS}. Got {self.obs_token_layout!r}."
            )
        if not (isinstance(self.prompt_training, (int, float)) and 0.0 <= self.prompt_training <= 1.0):
            raise ValueError(f"`prompt_training` must be a fraction in [0, 1]. Got {self.prompt_training!r}.")
        if self.prompt_training and self.base_policy_path:
            raise ValueError("`prompt_training` needs the transformer base; a wrapped `base_policy_path` U-Net "
                             "has no cross-attention memory to train prompts into.")
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                "`n_action_steps` must be <= `horizon - n_obs_steps + 1` (the actions executed must lie "
                f"in the predicted chunk). Got n_action_steps={self.n_action_steps}, "
                f"horizon={self.horizon}, n_obs_steps={self.n_obs_steps}."
            )
        if self.aux_lr is not None and (isinstance(self.aux_lr, bool) or not (
                isinstance(self.aux_lr, (int, float)) and 0 < self.aux_lr < float("inf"))):
            raise ValueError(f"`aux_lr` must be a positive, finite learning rate or None. Got {self.aux_lr!r}.")
        if any(value is not None for value in (self.use_ema, self.ema_power, self.ema_max_decay)):
            raise ValueError(USE_EMA_REMOVED)
        if self.force_model not in FORCE_MODELS:
            raise ValueError(f"`force_model` must be one of {FORCE_MODELS}. Got {self.force_model!r}.")
        dims = self.force_position_dims
        if dims is not None and (not isinstance(dims, (list, tuple)) or not dims or any(
                isinstance(d, bool) or not isinstance(d, int) or d < 0 for d in dims) or len(set(dims)) != len(dims)):
            raise ValueError("`force_position_dims` must be a non-empty list of distinct, non-negative "
                             f"`observation.state` indices. Got {dims!r}.")
        if dims is not None:  # the declared type; draccus cannot save a list given from Python
            self.force_position_dims = tuple(dims)
        if self.force_model == "contact" and dims is None:
            raise ValueError("`force_model=contact` needs `force_position_dims`: the `observation.state` "
                             "indices of the tool position the actions command (e.g. [0, 1, 2]).")
        anchors = self.force_anchor_dims
        if anchors is not None:
            if self.force_model != "contact":
                raise ValueError("`force_anchor_dims` belongs to `force_model=contact`.")
            if not isinstance(anchors, (list, tuple)) or not anchors or any(
                    isinstance(d, bool) or not isinstance(d, int) or d < 0 for d in anchors) \
                    or len(anchors) % len(dims):
                raise ValueError("`force_anchor_dims` must be non-negative `observation.environment_state` indices, "
                                 f"{len(dims)} per scene point (as `force_position_dims`). Got {anchors!r}.")
            self.force_anchor_dims = tuple(anchors)
        if self.sampler not in SAMPLERS:
            raise ValueError(f"`sampler` must be one of {SAMPLERS}. Got {self.sampler!r}.")
        self.guidance.validate()
        if not isinstance(self.step_force_model, bool):
            raise ValueError(f"`step_force_model` must be true or false. Got {self.step_force_model!r}.")
        scale = self.step_force_scale
        if scale is not None and (isinstance(scale, bool) or not isinstance(scale, (int, float))
                                  or not 0 < scale < math.inf):
            raise ValueError(f"`step_force_scale` must be a positive, finite force or None. Got {scale!r}.")
        if self.step_force_model and dims is None:
            raise ValueError("`step_force_model` needs `force_position_dims`: the `observation.state` indices of "
                             "the tool position the actions command, from which it reads the commanded offset.")
        self.validate_step_force_inputs()
        self.memory.validate()
        if self.num_inference_steps is not None and not (
            0 < self.num_inference_steps <= self.num_train_timesteps
        ):
            raise ValueError(
                f"`num_inference_steps` must be in [1, num_train_timesteps={self.num_train_timesteps}]. "
                f"Got {self.num_inference_steps}."
            )

    def validate_step_force_inputs(self) -> None:
        """Check what h_phi reads besides the state and the action (`step_force_motion`,
        `step_force_frame_dims`); `lerobot-ragdiff-fit-force` calls it after setting them."""
        if not isinstance(self.step_force_motion, bool):
            raise ValueError(f"`step_force_motion` must be true or false. Got {self.step_force_motion!r}.")
        if self.step_force_motion and self.n_obs_steps < 2:
            raise ValueError("`step_force_motion` reads the tool's displacement between the window's last two "
                             f"observations: it needs n_obs_steps >= 2. Got {self.n_obs_steps}.")
        points = self.step_force_frame_dims
        if points is None:
            return
        if not isinstance(points, (list, tuple)) or len(points) < 4 or len(points) % 2 or any(
                isinstance(d, bool) or not isinstance(d, int) or d < 0 for d in points):
            raise ValueError("`step_force_frame_dims` must be non-negative `observation.environment_state` "
                             f"indices, an (x, y) pair per keypoint, at least two keypoints. Got {points!r}.")
        if self.force_position_dims is None or len(self.force_position_dims) != 2:
            raise ValueError("`step_force_frame_dims` puts a planar tool in an object's frame: it needs two "
                             f"`force_position_dims` (x, y). Got {self.force_position_dims!r}.")
        self.step_force_frame_dims = tuple(points)

    def get_optimizer_preset(self):
        from lerobot.optim import AdamWConfig

        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
        )
