"""The benchmark's tasks, their recipes and its budgets: which env each task runs, how its base is trained
and evaluated (recipes.toml), how much data and training it gets, and how many evaluation episodes each
protocol uses.

Every task uses state-based observations (no cameras) and the same small ragdiff base
(d_model 128, 4 layers), so the suite trains on a 2-core CPU; the docs say so beside the results.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

PUSHT = "pusht_constrained"
CAREGIVING_TASKS = ("BedBathing-v0", "MedicineHandover-v0", "Serving-v0", "ShelfCleaning-v0", "DrinkFetching-v0")
TASKS = (PUSHT, *CAREGIVING_TASKS)
MODES = ("dp", "cg", "sr", "iatten", "value", "ragdiff", "ragdiff_guard")
# Modes that read PrefMem. The others (DP, CG-DP, SR, V-DP) see only what the user states on the
# preference channel.
MEMORY_MODES = ("iatten", "ragdiff", "ragdiff_guard")
# The paper's baselines (Sec. V-B): RAG-Diff's targets are set against these. I-Atten DP and V-DP are its
# ablations (RAG-Diff without value guidance, without I-Atten); the report shows them beside.
BASELINE_MODES = ("dp", "cg", "sr")
ABLATION_MODES = ("iatten", "value")
LANGUAGE_TASK = "DrinkFetching-v0"

# Each task's recipe (recipes.toml): its `lerobot-train` flags, guidance settings, evaluation sampling and
# force fits. The names below are views of it.
RECIPES_FILE = Path(__file__).with_name("recipes.toml")
RECIPE_TABLES = ("policy", "train", "layout_guidance", "guidance", "eval", "step_fit")
RECIPE_VALUES = ("force_fit", "dagger", "frames_after_success")


def load_recipes(path: Path = RECIPES_FILE) -> tuple[dict, dict[str, dict]]:
    """(the shared base, {task: its recipe}) of a recipes file; an unknown task or entry is an error."""
    recipes = tomllib.loads(Path(path).read_text())
    base = recipes.pop("base", {})
    if set(base) - {"policy"}:
        raise ValueError(f"{path}: [base] holds only a `policy` table, got {sorted(base)}")
    for task, recipe in recipes.items():
        if task not in TASKS:
            raise ValueError(f"{path}: {task!r} is not a benchmark task; choose from {', '.join(TASKS)}")
        if unknown := set(recipe) - set(RECIPE_TABLES) - set(RECIPE_VALUES):
            raise ValueError(f"{path}: {task}'s recipe has unknown entries {sorted(unknown)}; "
                             f"known: {', '.join(RECIPE_TABLES + RECIPE_VALUES)}")
    return base, recipes


_BASE, RECIPES = load_recipes()


def _tables(name: str) -> dict[str, dict]:
    return {task: recipe[name] for task, recipe in RECIPES.items() if name in recipe}


POLICY_FLAGS: dict = _BASE.get("policy", {})
TASK_POLICY_FLAGS = _tables("policy")
TASK_TRAIN_FLAGS = _tables("train")
GUIDANCE_SCALES = _tables("guidance")
TASK_GUIDANCE = _tables("layout_guidance")
EVAL_SAMPLING: dict[str, dict[str, int]] = _tables("eval")
STEP_FIT_TASKS: dict[str, dict[str, float | str]] = _tables("step_fit")
FORCE_FIT_TASKS = tuple(task for task, recipe in RECIPES.items() if recipe.get("force_fit"))
DAGGER_TASKS = tuple(task for task, recipe in RECIPES.items() if recipe.get("dagger"))
DEMO_FRAMES_AFTER_SUCCESS: dict[str, int] = {task: recipe["frames_after_success"] for task, recipe in RECIPES.items()
                                             if "frames_after_success" in recipe}
# The step fit's rollouts run on env seeds STEP_FIT_SEED on.
STEP_FIT_SEED = 8000
# DAgger's rollouts run in DAGGER_RECORDERS recorders side by side (one per core here); iteration k's
# recorder w executes env seeds DAGGER_SEED + 100 (k - 1) + 500 w on, so each recorder has at most 100
# rollouts and iterations stay below 6500 and 7000.
DAGGER_SEED = 6000
DAGGER_RECORDERS = 2
DAGGER_MAX_ROLLOUTS = 100 * DAGGER_RECORDERS
DAGGER_MAX_ITERATIONS = 5


def dagger_seed(iteration: int, recorder: int) -> int:
    """The first env seed of DAgger iteration `iteration`'s (1-based) recorder `recorder`."""
    return DAGGER_SEED + 100 * (iteration - 1) + 500 * recorder


def policy_flags(task: str) -> dict:
    """`--policy.*` flags of `lerobot-train` for `task`'s base."""
    return POLICY_FLAGS | TASK_POLICY_FLAGS.get(task, {})


def train_flags(task: str) -> dict:
    """`task`'s other `lerobot-train` flags (`--<name>=<value>`), for its training and warm restart."""
    return dict(TASK_TRAIN_FLAGS.get(task, {}))


def eval_sampling(task: str) -> dict[str, int]:
    """`task`'s EVAL_SAMPLING: policy config overrides (`n_action_steps`, `num_inference_steps`)."""
    return dict(EVAL_SAMPLING.get(task, {}))


# The guidance settings that read the step force model h_phi (STEP_FIT_TASKS' fitted checkpoints).
STEP_FORCE_SETTINGS = ("replan_on_predicted_force", "guard_each_step", "value_force_model")


def eval_overrides(task: str, checkpoint: Path | None = None) -> dict[str, float | str | int]:
    """PolicyRunner config overrides of `task` at evaluation: its sampling (EVAL_SAMPLING), its
    `--policy.guidance.*` settings and its layout guidance (TASK_GUIDANCE). Given a `checkpoint` without
    h_phi (one given to the benchmark, the embedded demo one), the settings that read h_phi are left out."""
    guidance = GUIDANCE_SCALES.get(task, {}) | TASK_GUIDANCE.get(task, {})
    if checkpoint is not None and not has_step_force_model(checkpoint):
        guidance = {name: value for name, value in guidance.items() if name not in STEP_FORCE_SETTINGS}
    return eval_sampling(task) | {f"guidance.{name}": value for name, value in guidance.items()}


def has_step_force_model(checkpoint: Path) -> bool:
    """Whether the pretrained_model folder `checkpoint` carries h_phi (`step_force_model`)."""
    try:
        return bool(json.loads((Path(checkpoint) / "config.json").read_text()).get("step_force_model", False))
    except (OSError, json.JSONDecodeError, AttributeError):
        return False  # no readable config: loading the checkpoint reports it


@dataclass(frozen=True)
class Budget:
    """Sizes of one benchmark run. `demos` and `train_steps` are per task unless `task_demos` /
    `task_train_steps` name it."""

    name: str
    demos: int
    train_steps: int
    batch_size: int
    q1_episodes: int
    q2_users: int
    language_episodes: int
    episode_length: int | None  # None: each task's own length
    save_freq: int
    # DataLoader workers of `lerobot-train`: beside the one-thread update they save the time a batch
    # takes to load in the main process.
    num_workers: int = 0
    # Updates of g_phi alone after training (`lerobot-ragdiff-fit-force`), for FORCE_FIT_TASKS.
    force_fit_steps: int = 0
    # Rollouts of the base and updates of h_phi on them, for STEP_FIT_TASKS (0 rollouts: none).
    step_fit_rollouts: int = 0
    step_fit_steps: int = 0
    task_demos: tuple[tuple[str, int], ...] = ()
    task_train_steps: tuple[tuple[str, int], ...] = ()
    # Q1 episodes per task where not `q1_episodes` (the cheap caregiving episodes get more).
    task_q1_episodes: tuple[tuple[str, int], ...] = ()
    # DAgger for DAGGER_TASKS after training: `dagger_iterations` times, the base executes
    # `dagger_rollouts` episodes (`dp`, beta 0), the expert labels every state it visits, and a new base
    # is trained from scratch, with the same flags, on the demonstrations and every labelled rollout so
    # far. 0 iterations: none.
    dagger_iterations: int = 0
    dagger_rollouts: int = 0
    # A warm restart, per task, after training and DAgger: the base trained this many steps more from
    # its own weights on the same data, with a fresh warm-up and cosine schedule. Not for a given
    # checkpoint.
    task_restart_steps: tuple[tuple[str, int], ...] = ()
    # DP's Q1 success each task's base should reach (the report checks it); None: not a target here.
    base_success: float | None = None
    # At most this many checkpoints per training (about 8 MB each for PushT): a long schedule saves
    # every multiple of `save_freq` that keeps within it, so a resume loses at most a twelfth of it.
    max_checkpoints: int = 12

    def __post_init__(self):
        if not 0 <= self.dagger_iterations <= DAGGER_MAX_ITERATIONS:
            raise ValueError(f"Budget {self.name!r}: dagger_iterations must be in [0, {DAGGER_MAX_ITERATIONS}] "
                             f"(the env seeds of later iterations would reach {DAGGER_SEED + 500}), "
                             f"got {self.dagger_iterations}")
        self._check_per_task("task_restart_steps", "steps")
        self._check_per_task("task_q1_episodes", "episodes")
        if not 0 <= self.dagger_rollouts <= DAGGER_MAX_ROLLOUTS or (self.dagger_iterations and not self.dagger_rollouts):
            raise ValueError(f"Budget {self.name!r}: dagger_rollouts must be in [1, {DAGGER_MAX_ROLLOUTS}] with "
                             f"dagger_iterations > 0 (each of the {DAGGER_RECORDERS} recorders has at most 100 env "
                             f"seeds), got {self.dagger_rollouts}")

    def _check_per_task(self, field: str, unit: str) -> None:
        """A per-task entry (`task_restart_steps`, `task_q1_episodes`): benchmark tasks, positive ints."""
        bad = {task: n for task, n in getattr(self, field) if task not in TASKS or not (isinstance(n, int) and n > 0)}
        if bad:
            raise ValueError(f"Budget {self.name!r}: {field} must name benchmark tasks with a positive "
                             f"number of {unit}, got {bad}")

    def dagger_iterations_for(self, task: str) -> int:
        return self.dagger_iterations if task in DAGGER_TASKS else 0

    def demos_for(self, task: str) -> int:
        return dict(self.task_demos).get(task, self.demos)

    def q1_episodes_for(self, task: str) -> int:
        return dict(self.task_q1_episodes).get(task, self.q1_episodes)

    def steps_for(self, task: str) -> int:
        return dict(self.task_train_steps).get(task, self.train_steps)

    def restart_steps_for(self, task: str) -> int:
        return dict(self.task_restart_steps).get(task, 0)

    def save_freq_for(self, task: str, steps: int | None = None) -> int:
        """`lerobot-train`'s `--save_freq` for `task`'s training (or one of `steps`): the smallest multiple
        of `save_freq` that saves at most `max_checkpoints` times, and never more rarely than once, at the end."""
        steps = self.steps_for(task) if steps is None else steps
        per_checkpoint = math.ceil(steps / self.max_checkpoints)
        return min(steps, self.save_freq * math.ceil(per_checkpoint / self.save_freq))


BUDGETS = {
    # ~10 minutes for all six tasks on 2 CPU cores: checks the pipeline, not the policy.
    "smoke": Budget("smoke", demos=4, train_steps=40, batch_size=16,
                    q1_episodes=2, q2_users=1, language_episodes=2, episode_length=40, save_freq=40,
                    force_fit_steps=20, step_fit_rollouts=2, step_fit_steps=20, dagger_iterations=1,
                    dagger_rollouts=2, task_restart_steps=((PUSHT, 20),)),
    # The docs' table: hours of training per task on 2 CPU cores (PushT's base, with its DAgger
    # iteration and warm restart, about 6 h), so the whole suite does not fit one working session.
    # The bases with few frames per demonstration (BedBathing, MedicineHandover, DrinkFetching) get 200
    # demonstrations. Q1's episode counts keep a paired success difference's 95 % interval narrow
    # enough that a verdict does not turn on one or two episodes' luck; the caregiving tasks' episodes
    # are cheap, so they get 200. Q2's 24 users do the same for a trials 2-3 rate.
    "full": Budget("full", demos=60, train_steps=2500, batch_size=64,
                   q1_episodes=50, q2_users=24, language_episodes=12, episode_length=None, save_freq=500, num_workers=2,
                   task_q1_episodes=tuple((task, 200) for task in CAREGIVING_TASKS),
                   force_fit_steps=20_000, step_fit_rollouts=80, step_fit_steps=10_000, base_success=0.5,
                   dagger_iterations=1, dagger_rollouts=160, task_restart_steps=((PUSHT, 24_000),),
                   task_demos=((PUSHT, 400), ("BedBathing-v0", 200), ("MedicineHandover-v0", 200),
                               ("DrinkFetching-v0", 200)),
                   task_train_steps=((PUSHT, 24_000), ("BedBathing-v0", 4000), ("ShelfCleaning-v0", 2000),
                                     ("Serving-v0", 2500), ("MedicineHandover-v0", 5000),
                                     ("DrinkFetching-v0", 12_000))),
}


def task_slug(task: str) -> str:
    return task.removesuffix("-v0")


def env_type(task: str) -> str:
    return PUSHT if task == PUSHT else "caregiving"


def env_flags(task: str) -> list[str]:
    """`--env.*` flags of the recorder / lerobot-train for `task` (state observations)."""
    if task == PUSHT:
        return [f"--env.type={PUSHT}", "--env.obs_type=environment_state_agent_pos"]
    return ["--env.type=caregiving", f"--env.task={task}", "--env.obs_type=environment_state_agent_pos"]


def make_env_config(task: str, **overrides):
    """The LeRobot env config of `task` (state observations), with `overrides` (e.g. a schedule)."""
    if task == PUSHT:
        from gym_pusht_constrained.env_config import PushtConstrainedEnvConfig

        return PushtConstrainedEnvConfig(obs_type="environment_state_agent_pos", **overrides)
    if task not in CAREGIVING_TASKS:
        raise ValueError(f"Unknown benchmark task {task!r}; choose from {', '.join(TASKS)}")
    from gym_caregiving.env_config import CaregivingEnvConfig

    return CaregivingEnvConfig(task=task, obs_type="environment_state_agent_pos", **overrides)


def parse_tasks(value: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    names = [t.strip() for t in (value.split(",") if isinstance(value, str) else value) if t.strip()]
    if names == ["all"]:
        return TASKS
    by_slug = {task_slug(t).lower(): t for t in TASKS}
    out = []
    for name in names:
        task = name if name in TASKS else by_slug.get(name.lower())
        if task is None:
            raise ValueError(f"Unknown benchmark task {name!r}; choose from {', '.join(TASKS)} (or 'all')")
        out.append(task)
    if not out:
        raise ValueError("`tasks` is empty")
    return tuple(dict.fromkeys(out))


def parse_modes(value: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    names = [m.strip() for m in (value.split(",") if isinstance(value, str) else value) if m.strip()]
    if names == ["all"]:
        return MODES
    bad = [m for m in names if m not in MODES]
    if bad or not names:
        raise ValueError(f"Unknown sampler mode(s) {bad or names}; choose from {', '.join(MODES)} (or 'all')")
    return tuple(dict.fromkeys(names))
