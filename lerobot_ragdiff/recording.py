"""Recording scripted demonstrations into a LeRobotDataset (v3), for any of the project's envs.

``lerobot-ragdiff-record`` (``lerobot_ragdiff/scripts/record.py``) is a thin CLI over `record_dataset`.
It knows nothing about a particular env: an env plugs in through the interface below.

The recorder interface
======================
An env type ``T`` (``--env.type=T``) is recordable when

1. its LeRobot ``EnvConfig`` subclass is registered (``@EnvConfig.register_subclass("T")``), and its
   package ``cfg.package_name`` (``gym_T``) registers ``cfg.gym_id`` on import. The recorder builds one
   env with ``gym.make(cfg.gym_id, disable_env_checker=True, **cfg.gym_kwargs)`` -- what
   ``lerobot-eval`` builds -- and names dataset keys with ``cfg.features_map`` (``agent_pos`` ->
   ``observation.state``, ``environment_state`` -> ``observation.environment_state``, ``pixels`` ->
   ``observation.image``, a dict of cameras ``pixels/<cam>`` -> ``observation.images.<cam>``, any other
   observation key ``k`` -> ``features_map.get(k, "observation.<k>")``, e.g. ``force`` ->
   ``observation.force``, ``preference`` -> ``observation.preference``);

2. that package has a top-level factory ``make_expert(env, careful: bool, rng: np.random.Generator)``
   returning an object with ``reset(observation, info)`` (called after each ``env.reset``) and
   ``act(observation, info) -> np.ndarray`` (an action of ``env.action_space``). The expert may read
   the unwrapped env's privileged state; ``careful=False`` is the variant that ignores the user;

3. optionally, the unwrapped env provides
   - ``task_description: str`` -- the episode's task string (``lerobot-eval`` reads the same attribute),
     read after ``reset``; default ``cfg.task``;
   - ``user_parameters() -> dict`` -- a JSON-serialisable description of the episode's simulated user;
   - ``observation_names: dict[str, list[str]]`` -- per observation key (and ``"action"``), the names
     of the vector's entries (stored as the dataset features' ``names``);
   - ``info["user_preference"]`` (each step and at reset): the user's *true* preference vector (same
     layout as the ``preference`` observation) -- recorded per frame as ``annotation.preference``;
   - ``episode_metric_keys: tuple[str, ...]`` -- scalar keys of the last step's ``info`` to keep as
     the episode's metrics (default `DEFAULT_METRICS`).

What gets written
=================
Per frame: the mapped observation keys, ``action`` (the expert's action at that observation),
``annotation.careful`` (1.0 careful / 0.0 careless expert), ``annotation.preference`` (when the env
provides it) and the task string. Keys outside ``observation.*`` / ``action`` are ignored by LeRobot's
policies, so annotations never become policy inputs.

With ``action_noise > 0`` the env is stepped with the expert's action plus a perturbation (DART, Laskey
et al. 2017: the demonstrations then visit the states a policy that errs a little drifts into, and show
the expert's correction from there); ``action`` stays the expert's and ``annotation.executed_action``
holds what was executed.

With ``dagger_policy_path`` (DAgger, Ross et al. 2011) the env is stepped with a trained policy's
actions (``dp`` sampling) and the expert, built with ``make_expert(env, careful, rng, relabel=True)``,
labels every state the policy visits: ``action`` is what the expert would do there and
``annotation.executed_action`` what the policy did. With probability ``dagger_expert_fraction`` (DAgger's
beta) a step executes the expert's action instead. Every episode is saved, whatever its outcome: the
outcome is the policy's, and the labels are the expert's either way. An env package whose
``make_expert`` takes no ``relabel`` cannot be recorded this way.

Per episode: one JSON line in ``<root>/meta/ragdiff_episodes.jsonl`` (`EPISODE_LOG`) with the dataset
episode index, the env seed, the expert variant, the task, ``user_parameters()``, the metrics and,
when executed actions are not the labels, ``execution`` (the noise, the DAgger policy and its beta).
It is pushed to the Hub with the dataset; `load_episode_log` reads it back.

Durability: the dataset is finalised (parquet files closed, metadata flushed) every
``checkpoint_every`` saved episodes and on any Python-level failure (exception, Ctrl-C, SIGTERM), so
the episodes saved before a failure stay readable; the episode in progress is dropped. A hard kill
(SIGKILL) loses the episodes since the last checkpoint; if it lands in the milliseconds of writing
one, `repair_dataset` (run by ``resume=True``) restores the last checkpoint. ``resume=True`` continues
an interrupted recording where it stopped (same seeds, same careful/careless assignment).
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import inspect
import logging
import math
import signal
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .dataset_repair import CHECKPOINT_DIR, repair_dataset, snapshot  # noqa: F401 - callers name them here
from .env_factory import make_env
from .episode_log import EPISODE_LOG, append_record, load_episode_log, trim_log, write_merged_log  # noqa: F401
from .keys import ANNOTATION_CAREFUL, ANNOTATION_EXECUTED, ANNOTATION_PREFERENCE

logger = logging.getLogger(__name__)

DEFAULT_METRICS = ("is_success", "coverage", "force_violation_rate", "afford_violation_rate")


@dataclass
class RecordSettings:
    """What `record_dataset` needs (the CLI's flags, without the env config)."""

    repo_id: str
    root: str | Path | None = None
    episodes: int = 50
    careless_fraction: float = 0.3
    seed: int = 0
    keep_failed: bool = False
    max_attempts: int | None = None
    # Frames the expert keeps acting after the env reports success (e.g. keeps holding the bottle
    # still), so the demonstrations show what to do once the goal is reached, not only how to reach it.
    frames_after_success: int = 0
    # Std of the perturbation added to the executed action, per action dimension and in the action's
    # units (0: none); consecutive perturbations are AR(1) with coefficient `action_noise_correlation`, so
    # the agent is pushed off course for a while rather than jittered.
    action_noise: float = 0.0
    action_noise_correlation: float = 0.0
    # DAgger: a policy checkpoint (a `pretrained_model` folder) whose actions are executed while the
    # expert labels the states it visits; each step executes the expert's action instead with
    # probability `dagger_expert_fraction` (DAgger's beta).
    dagger_policy_path: str | Path | None = None
    dagger_expert_fraction: float = 0.0
    resume: bool = False
    checkpoint_every: int = 1
    image_writer_threads: int = 4
    push_to_hub: bool = False
    private: bool = False

    @property
    def executes_other_actions(self) -> bool:
        """Whether the env is stepped with actions other than the labels (noise or a DAgger policy)."""
        return self.action_noise > 0 or self.dagger_policy_path is not None

    def execution(self) -> dict | None:
        """How executed actions differ from the labels, as each episode's log records it (None: they don't)."""
        if not self.executes_other_actions:
            return None
        execution = {"action_noise": float(self.action_noise),
                     "action_noise_correlation": float(self.action_noise_correlation)}
        if self.dagger_policy_path is not None:
            execution |= {"dagger_policy_path": str(Path(self.dagger_policy_path).resolve()),
                          "dagger_expert_fraction": float(self.dagger_expert_fraction)}
        return execution

    def __post_init__(self):
        if not isinstance(self.episodes, int) or self.episodes <= 0:
            raise ValueError(f"`episodes` must be a positive integer. Got {self.episodes!r}.")
        if not 0.0 <= float(self.careless_fraction) <= 1.0:
            raise ValueError(f"`careless_fraction` must be in [0, 1]. Got {self.careless_fraction!r}.")
        if not isinstance(self.checkpoint_every, int) or self.checkpoint_every <= 0:
            raise ValueError(f"`checkpoint_every` must be a positive integer. Got {self.checkpoint_every!r}.")
        if self.max_attempts is not None and self.max_attempts < self.episodes:
            raise ValueError(f"`max_attempts` ({self.max_attempts}) must be >= `episodes` ({self.episodes}).")
        if not isinstance(self.frames_after_success, int) or self.frames_after_success < 0:
            raise ValueError(f"`frames_after_success` must be a non-negative integer. Got {self.frames_after_success!r}.")
        if not (math.isfinite(float(self.action_noise)) and self.action_noise >= 0.0):
            raise ValueError(f"`action_noise` must be a finite number >= 0. Got {self.action_noise!r}.")
        if not 0.0 <= float(self.action_noise_correlation) < 1.0:
            raise ValueError(f"`action_noise_correlation` must be in [0, 1). Got {self.action_noise_correlation!r}.")
        if not 0.0 <= float(self.dagger_expert_fraction) <= 1.0:
            raise ValueError(f"`dagger_expert_fraction` must be in [0, 1]. Got {self.dagger_expert_fraction!r}.")
        if self.dagger_policy_path is not None and not (Path(self.dagger_policy_path) / "config.json").is_file():
            raise FileNotFoundError(
                f"`dagger_policy_path` {str(self.dagger_policy_path)!r} is not a policy checkpoint (no config.json "
                "in it); pass a `pretrained_model` folder.")
        if not self.repo_id or "/" not in self.repo_id:
            raise ValueError(f"`dataset.repo_id` must look like 'user/name'. Got {self.repo_id!r}.")


# ---------------------------------------------------------------------------------------------- env side
def expert_factory(env_cfg, relabel: bool = False) -> Callable:
    """The env package's ``make_expert(env, careful, rng)``; with `relabel`, one that labels the states
    another controller drives (``make_expert(..., relabel=True)``)."""
    module = importlib.import_module(env_cfg.package_name)
    factory = getattr(module, "make_expert", None)
    if not callable(factory):
        raise TypeError(
            f"Env package '{env_cfg.package_name}' has no `make_expert(env, careful, rng)`: it cannot be "
            "recorded (see lerobot_ragdiff.recording for the interface)."
        )
    if not relabel:
        return factory
    if "relabel" not in inspect.signature(factory).parameters:
        raise TypeError(
            f"Env package '{env_cfg.package_name}''s `make_expert` takes no `relabel`: its expert cannot "
            "label a policy's states, so it cannot be recorded with a DAgger policy."
        )
    return functools.partial(factory, relabel=True)


def _obs_items(observation_space) -> list[tuple[str, Any]]:
    """(observation key, Box space) pairs, cameras of a `pixels` dict as 'pixels/<cam>'."""
    from gymnasium import spaces

    if not isinstance(observation_space, spaces.Dict):
        raise TypeError("The recorder needs a dict observation space (keys agent_pos, pixels, ...).")
    items = []
    for key, space in observation_space.spaces.items():
        if isinstance(space, spaces.Dict):
            items += [(f"{key}/{sub}", s) for sub, s in space.spaces.items()]
        else:
            items.append((key, space))
    return items


def _dataset_key(obs_key: str, features_map: dict[str, str]) -> str:
    if obs_key in features_map:
        return features_map[obs_key]
    if obs_key.startswith("pixels/"):
        return f"observation.images.{obs_key.split('/', 1)[1]}"
    return f"observation.{obs_key}"


def dataset_features(env, env_cfg, reset_info: dict, executed_action: bool = False) -> tuple[dict, dict[str, str]]:
    """LeRobot feature spec and the observation-key -> dataset-key map for `env`."""
    unwrapped = env.unwrapped
    names = dict(getattr(unwrapped, "observation_names", {}) or {})
    features: dict[str, dict] = {}
    key_map: dict[str, str] = {}
    for obs_key, space in _obs_items(env.observation_space):
        ds_key = _dataset_key(obs_key, env_cfg.features_map)
        shape = tuple(int(s) for s in space.shape)
        is_image = space.dtype == np.uint8 and len(shape) == 3 and shape[-1] in (1, 3, 4)
        if is_image:
            features[ds_key] = {"dtype": "image", "shape": shape, "names": ["height", "width", "channels"]}
        else:
            n = names.get(obs_key)
            features[ds_key] = {"dtype": "float32", "shape": shape,
                                "names": list(n) if n is not None and len(n) == math.prod(shape) else None}
        key_map[obs_key] = ds_key
    act_shape = tuple(int(s) for s in env.action_space.shape)
    act_names = names.get("action")
    features["action"] = {"dtype": "float32", "shape": act_shape,
                          "names": list(act_names) if act_names is not None else None}
    features[ANNOTATION_CAREFUL] = {"dtype": "float32", "shape": (1,), "names": None}
    if executed_action:
        features[ANNOTATION_EXECUTED] = dict(features["action"])
    if "user_preference" in reset_info:
        pref = np.asarray(reset_info["user_preference"])
        features[ANNOTATION_PREFERENCE] = {"dtype": "float32", "shape": tuple(pref.shape),
                                           "names": list(names["preference"]) if "preference" in names else None}
    return features, key_map


def _flatten_obs(observation: dict) -> dict:
    out = {}
    for k, v in observation.items():
        if isinstance(v, dict):
            out.update({f"{k}/{sub}": x for sub, x in v.items()})
        else:
            out[k] = v
    return out


def make_frame(observation, action, info, careful: bool, task: str, features: dict, key_map: dict,
               executed=None) -> dict:
    frame = {}
    for obs_key, value in _flatten_obs(observation).items():
        ds_key = key_map.get(obs_key)
        if ds_key is None:
            continue
        if features[ds_key]["dtype"] == "image":
            frame[ds_key] = np.asarray(value, dtype=np.uint8)
        else:
            frame[ds_key] = np.asarray(value, dtype=np.float32).reshape(features[ds_key]["shape"])
    frame["action"] = np.asarray(action, dtype=np.float32).reshape(features["action"]["shape"])
    frame[ANNOTATION_CAREFUL] = np.array([1.0 if careful else 0.0], dtype=np.float32)
    if ANNOTATION_EXECUTED in features:
        frame[ANNOTATION_EXECUTED] = np.asarray(action if executed is None else executed,
                                                dtype=np.float32).reshape(features["action"]["shape"])
    if ANNOTATION_PREFERENCE in features:
        frame[ANNOTATION_PREFERENCE] = np.asarray(info["user_preference"], dtype=np.float32)
    frame["task"] = task
    return frame


def _jsonable(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return v if math.isfinite(v) else None
    if isinstance(v, np.ndarray):
        return [_jsonable(x) for x in v.tolist()]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v


def careless_slots(n_episodes: int, fraction: float, seed: int) -> np.ndarray:
    """Which of the `n_episodes` saved episodes are careless: exactly round(fraction * n), at random."""
    n_careless = int(round(fraction * n_episodes))
    perm = np.random.default_rng([seed, 7]).permutation(n_episodes)
    mask = np.zeros(n_episodes, dtype=bool)
    mask[perm[:n_careless]] = True
    return mask


class ActionPerturbation:
    """AR(1) Gaussian perturbation of executed actions, clipped to the action space (see `RecordSettings`)."""

    def __init__(self, action_space, std: float, correlation: float, rng: np.random.Generator):
        self.low, self.high = action_space.low, action_space.high
        self.std, self.rho, self.rng = float(std), float(correlation), rng
        self.state = np.zeros(action_space.shape)

    def __call__(self, action: np.ndarray) -> np.ndarray:
        if self.std == 0.0:
            return action
        # stationary std `std` whatever the correlation
        fresh = self.rng.normal(0.0, self.std, size=self.state.shape)
        self.state = self.rho * self.state + math.sqrt(1.0 - self.rho ** 2) * fresh
        return np.clip(action + self.state, self.low, self.high).astype(action.dtype)


class PolicyExecutor:
    """DAgger's executed policy: a trained policy's action or, with probability `expert_fraction`, the
    expert's (see `RecordSettings`)."""

    def __init__(self, runner, expert_fraction: float):
        self.runner, self.expert_fraction = runner, float(expert_fraction)
        self.rng: np.random.Generator | None = None  # the episode's, given by `reset`

    @classmethod
    def from_pretrained(cls, path, env_cfg, expert_fraction: float) -> "PolicyExecutor":
        from .evaluation import PolicyRunner

        return cls(PolicyRunner.from_pretrained(path, env_cfg, sampler="dp"), expert_fraction)

    def reset(self, rng: np.random.Generator, noise_seed: int) -> None:
        import torch

        self.runner.policy.reset()
        torch.manual_seed(noise_seed)  # the episode's sampling noise, as `evaluation.run_episode` seeds it
        self.rng = rng

    def __call__(self, observation: dict, task: str, expert_action: np.ndarray) -> np.ndarray:
        # the policy acts every step, so its observation history and action queue stay those of a rollout
        action = np.asarray(self.runner.act(observation, task), dtype=np.float32)
        if self.expert_fraction > 0 and self.rng.random() < self.expert_fraction:
            return expert_action
        return action


def feature_differences(recorded: dict, wanted: dict) -> list[str]:
    """How a dataset's features differ from those a recording would write, by name, dtype and shape
    (LeRobot's own index features left out)."""
    from lerobot.utils.constants import DEFAULT_FEATURES

    differences = []
    for key in sorted((set(recorded) | set(wanted)) - set(DEFAULT_FEATURES)):
        if key not in recorded:
            differences.append(f"{key} is not in the dataset")
        elif key not in wanted:
            differences.append(f"{key} is in the dataset, not in this recording")
        else:
            (dtype, shape), (now_dtype, now_shape) = ((f["dtype"], tuple(f["shape"])) for f in (recorded[key], wanted[key]))
            if (dtype, shape) != (now_dtype, now_shape):
                differences.append(f"{key} is {dtype} {shape} in the dataset, {now_dtype} {now_shape} here")
    return differences


class _Terminated(Exception):
    pass


def _raise_terminated(signum, frame):
    raise _Terminated(f"received signal {signum}")


# ---------------------------------------------------------------------------------------------- recording
def record_dataset(env_cfg, settings: RecordSettings, progress: bool = True):
    """Record `settings.episodes` expert episodes of `env_cfg` into a LeRobotDataset; returns its root."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import HF_LEROBOT_HOME
    from tqdm.auto import tqdm

    root = Path(settings.root) if settings.root is not None else HF_LEROBOT_HOME / settings.repo_id
    dagger = settings.dagger_policy_path is not None
    execution = settings.execution()  # once: it resolves the policy path
    make_expert = expert_factory(env_cfg, relabel=dagger)
    env = make_env(env_cfg)
    _, probe_info = env.reset(seed=settings.seed)
    features, key_map = dataset_features(env, env_cfg, probe_info,
                                         executed_action=settings.executes_other_actions)
    executor = (PolicyExecutor.from_pretrained(settings.dagger_policy_path, env_cfg, settings.dagger_expert_fraction)
                if dagger else None)
    use_images = any(ft["dtype"] == "image" for ft in features.values())
    writer_threads = settings.image_writer_threads if use_images else 0

    def open_resumed():
        return LeRobotDataset.resume(settings.repo_id, root=root, image_writer_threads=writer_threads)

    if settings.resume:
        if not (root / "meta" / "info.json").exists():
            raise FileNotFoundError(f"--resume=true but there is no dataset at {root}.")
        repair_dataset(root)
        dataset = open_resumed()
        differences = feature_differences(dataset.features, features)
        if differences:
            how = ("executed actions other than the labels (--action_noise, --dagger.policy_path)"
                   if any(d.startswith(ANNOTATION_EXECUTED) for d in differences) else "the env flags")
            raise ValueError(f"The dataset at {root} was recorded with other features ({'; '.join(differences)}): "
                             f"resume it with the {how} it was recorded with.")
        records = trim_log(root, dataset.meta.total_episodes)
        recorded_execution = records[-1].get("execution") if records else None
        if recorded_execution is not None and recorded_execution != execution:
            raise ValueError(f"The dataset at {root} was recorded with {recorded_execution} (--action_noise*, "
                             f"--dagger.*), not {execution}; resume it the same way.")
        saved = dataset.meta.total_episodes
        attempt = max((r["attempt"] for r in records), default=-1) + 1
    else:
        if root.exists() and any(root.iterdir()):
            raise FileExistsError(
                f"{root} already exists. Pass --resume=true to add episodes to it, or choose another "
                "--dataset.root."
            )
        if root.exists():
            root.rmdir()
        dataset = LeRobotDataset.create(
            repo_id=settings.repo_id,
            fps=env_cfg.fps,
            features=features,
            root=root,
            use_videos=False,
            image_writer_threads=writer_threads,
        )
        saved, attempt = 0, 0

    careless = careless_slots(settings.episodes, settings.careless_fraction, settings.seed)
    max_attempts = settings.max_attempts if settings.max_attempts is not None else 3 * settings.episodes
    metric_keys = tuple(getattr(env.unwrapped, "episode_metric_keys", DEFAULT_METRICS))
    max_steps = env_cfg.episode_length if hasattr(env_cfg, "episode_length") else None
    try:  # SIGTERM (a scheduler stopping the job) finalises the dataset like Ctrl-C does
        previous_sigterm = signal.signal(signal.SIGTERM, _raise_terminated)
    except ValueError:  # not the main thread
        previous_sigterm = None
    bar = tqdm(total=settings.episodes, initial=saved, desc=f"recording {env_cfg.type}", unit="ep",
               disable=not progress)
    n_success = 0
    try:
        while saved < settings.episodes:
            if attempt >= max_attempts:
                raise RuntimeError(
                    f"Only {saved}/{settings.episodes} episodes succeeded in {attempt} attempts; pass "
                    "--keep_failed=true to keep failed episodes, or raise --max_attempts."
                )
            careful = not careless[saved]
            ep_seed = settings.seed + attempt
            obs, info = env.reset(seed=ep_seed)
            expert = make_expert(env, careful=careful, rng=np.random.default_rng([settings.seed, attempt, 1]))
            expert.reset(obs, info)
            # its own stream, so the expert's choices (and a noise-free recording) are unchanged
            perturb = ActionPerturbation(env.action_space, settings.action_noise, settings.action_noise_correlation,
                                         np.random.default_rng([settings.seed, attempt, 2]))
            task = getattr(env.unwrapped, "task_description", None) or env_cfg.task or ""
            if executor is not None:
                executor.reset(np.random.default_rng([settings.seed, attempt, 3]), ep_seed)
            user = env.unwrapped.user_parameters() if hasattr(env.unwrapped, "user_parameters") else None
            n_frames = 0
            done = False
            while not done:
                action = np.asarray(expert.act(obs, info), dtype=np.float32)
                executed = perturb(action if executor is None else executor(obs, task, action))
                dataset.add_frame(make_frame(obs, action, info, careful, task, features, key_map, executed))
                n_frames += 1
                obs, _, terminated, truncated, info = env.step(executed)
                done = terminated or truncated or (max_steps is not None and n_frames >= max_steps)
            success = bool(info.get("is_success", False))
            if success and settings.frames_after_success:
                # the physics goes on past the env's termination; the episode's figures stay those of
                # the step that succeeded
                success_info = info
                for _ in range(settings.frames_after_success):
                    if max_steps is not None and n_frames >= max_steps:
                        break
                    # holding the goal is shown unperturbed
                    action = np.asarray(expert.act(obs, info), dtype=np.float32)
                    dataset.add_frame(make_frame(obs, action, info, careful, task, features, key_map))
                    n_frames += 1
                    obs, _, _, _, info = env.step(action)
                info = success_info
            if success or settings.keep_failed or dagger:
                dataset.save_episode()
                record = {
                    "episode_index": saved,
                    "attempt": attempt,
                    "seed": ep_seed,
                    "careful": careful,
                    "length": n_frames,
                    "task": task,
                    "user": user,
                    "metrics": {k: info[k] for k in metric_keys if k in info},
                }
                if execution is not None:
                    record["execution"] = execution
                append_record(root, _jsonable(record))
                saved += 1
                n_success += success
                bar.update(1)
                bar.set_postfix(success=f"{n_success}/{saved}", attempts=attempt + 1)
                if saved % settings.checkpoint_every == 0 and saved < settings.episodes:
                    dataset.finalize()
                    snapshot(root)
                    dataset = open_resumed()
            else:
                dataset.clear_episode_buffer()
            attempt += 1
    except BaseException:
        logger.error("Recording stopped after %d saved episodes; they stay readable at %s "
                     "(continue with --resume=true).", saved, root)
        with contextlib.suppress(Exception):
            if dataset.has_pending_frames():
                dataset.clear_episode_buffer()
        raise
    finally:
        bar.close()
        if previous_sigterm is not None:
            signal.signal(signal.SIGTERM, previous_sigterm)
        dataset.finalize()
        snapshot(root)
        env.close()

    if settings.push_to_hub:
        dataset.push_to_hub(private=settings.private)
    return root
