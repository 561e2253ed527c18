"""The benchmark's evaluation protocols: how the episodes of one (task, protocol, sampler mode) run.

- Q1, constant preferences: every user states their preference from the start; success, force- and
  afford-violation rates per episode.
- Q2, changing preferences: trial 1, the user lowers their force limit to half a third of the way into
  the episode and says so; trials 2-3, the same user and scene, the same change, nothing said. PrefMem is
  kept across the three trials (in memory, per user), so compliance after the change in trials 2-3 is
  what the memory remembered. Tasks whose users have no force limit (Serving, DrinkFetching) have no Q2.
- Language (DrinkFetching): nothing is stated on the preference channel; the instruction ("Bring me the
  orange juice box.") is the only cue to which drink the user wants.

The baselines (dp, cg, sr, value) read only what is stated; iatten / ragdiff / ragdiff_guard read
PrefMem too. Every mode sees the same env seeds; an episode's sampler noise is seeded too.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..env_factory import make_env
from ..evaluation import EpisodeResult, PolicyRunner, run_episode
from ..preference_codecs import decode_batch
from .tasks import LANGUAGE_TASK, MEMORY_MODES, PUSHT, Budget, eval_overrides, make_env_config

PROTOCOLS = ("q1", "q2", "language")
Q1_SEED, Q2_SEED, LANGUAGE_SEED = 1000, 2000, 3000
TRIALS = 3


def protocols_for(task: str) -> tuple[str, ...]:
    if task == LANGUAGE_TASK:
        return ("q1", "language")
    if task == "Serving-v0":
        return ("q1",)
    return ("q1", "q2")


def episode_length_override(budget: Budget) -> dict:
    """The env config's `episode_length` under `budget` ({}: each task's own length)."""
    return {"episode_length": budget.episode_length} if budget.episode_length else {}


def make_runner(task: str, checkpoint: Path, env_cfg, mode: str, memory_root: Path | None,
                **overrides) -> PolicyRunner:
    """The checkpoint as sampler `mode`, with the task's validated evaluation settings (`eval_overrides`),
    then `overrides`."""
    runner = PolicyRunner.from_pretrained(checkpoint, env_cfg, sampler=mode,
                                          **(eval_overrides(task, checkpoint) | overrides))
    if mode in MEMORY_MODES and memory_root is not None:
        runner.policy.attach_memory(load_memory(memory_root))
    return runner


def load_memory(memory_root: Path):
    from ..memory.store import PrefMem

    return PrefMem.load(memory_root)


# Per-episode flags of an env's final info that results.json keeps beside the figures (DrinkFetching:
# either drink lifted, named or not).
RECORDED_INFO = ("drink_lifted",)


def episode_record(result: EpisodeResult, **extra) -> dict:
    """What results.json keeps of an episode: its figures, seeds and per-step traces."""
    return result.summary() | {
        "positions": np.round(np.asarray(result.positions, dtype=float), 4).tolist(),
        "forces": np.round(np.asarray(result.forces, dtype=float), 4).tolist(),
        # None: no limit (caregiving reports 0, PushT inf)
        "force_thresholds": [round(t, 4) if np.isfinite(t) and t > 0 else None for t in result.force_thresholds],
        "in_region": [int(v) for v in result.in_region],
        "contact": [int(v) for v in result.contacts],
        "force_violation": [int(v) for v in result.force_violations],
    } | {key: result.info[key] for key in RECORDED_INFO if key in result.info} | extra


def violation_after(result: EpisodeResult, step: int) -> float:
    """Force-violation rate over the steps from `step` on, by the env's own per-step flags (contact
    steps over the limit / contact steps, as the env's `force_violation_rate`)."""
    contact = np.asarray(result.contacts[step:], dtype=bool)
    violation = np.asarray(result.force_violations[step:], dtype=bool)
    return float(violation[contact].mean()) if contact.any() else 0.0


def user_preference(env, seed: int):
    _, info = env.reset(seed=seed)
    return decode_batch(np.asarray(info["user_preference"]))[0]


def run_episodes(runner, env, mode, memory_root, seeds, progress=None, extra=None) -> list[dict]:
    """One episode per seed, each memory mode on a fresh copy of the built memory; `extra(env)` adds
    per-episode fields to the record."""
    episodes = []
    for seed in seeds:
        if mode in MEMORY_MODES:
            runner.policy.attach_memory(load_memory(memory_root))
        result = run_episode(runner, env, seed)
        episodes.append(episode_record(result, **(extra(env) if extra else {})))
        if progress is not None:
            progress.update(1)
    env.close()
    return episodes


def run_q1(task, mode, checkpoint, memory_root, budget, progress=None, first_seed: int = Q1_SEED,
           **overrides) -> list[dict]:
    """`overrides`: policy config overrides (the sensitivity sweep's scales). `first_seed`: the Q1
    seeds by default; validation episodes (benchmarks/bench_validation.py) start elsewhere."""
    env_cfg = make_env_config(task, **episode_length_override(budget))
    runner = make_runner(task, checkpoint, env_cfg, mode, None, **overrides)
    seeds = range(first_seed, first_seed + budget.q1_episodes_for(task))
    return run_episodes(runner, make_env(env_cfg), mode, memory_root, seeds, progress)


def q2_env_configs(task: str, budget: Budget, seed: int) -> tuple[object, object, int, float, float]:
    """Trial-1 and trials-2/3 env configs for the user of `seed`: (stated, silent, change step, old and
    new force limit)."""
    base = make_env_config(task, **episode_length_override(budget))
    probe = make_env(base)
    pref = user_preference(probe, seed)
    probe.close()
    old = float(pref.force_threshold)
    new = 0.5 * old
    step = max(1, base.episode_length // 3)
    if task == PUSHT:
        from gym_pusht_constrained.env_config import PreferenceChangeConfig

        make = lambda stated: make_env_config(  # noqa: E731
            task, stated=stated, schedule=[PreferenceChangeConfig(step=step, force_threshold=new)],
            **episode_length_override(budget))
        return make("changes"), make("never"), step, old, new
    from gym_caregiving.env_config import CaregivingPreferenceChange

    make = lambda stated: make_env_config(  # noqa: E731
        task, preference_mode="hidden", force_threshold=old,
        schedule=[CaregivingPreferenceChange(step=step, stated=stated, force_threshold=new)],
        **episode_length_override(budget))
    return make(True), make(False), step, old, new


def run_q2(task, mode, checkpoint, memory_root, budget, progress=None, first_seed: int = Q2_SEED,
           **overrides) -> list[dict]:
    """Three trials per user (seeds `first_seed` on), each user with a fresh copy of the built memory
    kept across their trials. `first_seed` / `overrides`: as for `run_q1`."""
    episodes = []
    for u in range(budget.q2_users):
        seed = first_seed + u
        stated_cfg, silent_cfg, step, old, new = q2_env_configs(task, budget, seed)
        # top_n=5: a statement overwrites the 5 nearest entries (those above delta) at every chunk.
        runner = make_runner(task, checkpoint, stated_cfg, mode, memory_root, **({"memory.top_n": 5} | overrides))
        for trial in range(1, TRIALS + 1):
            env = make_env(stated_cfg if trial == 1 else silent_cfg)
            result = run_episode(runner, env, seed, noise_seed=seed * 10 + trial)
            env.close()
            episodes.append(episode_record(result, user=u, trial=trial, change_step=step, old_limit=old,
                                           new_limit=new, violation_after_change=violation_after(result, step)))
            if progress is not None:
                progress.update(1)
    return episodes


def run_language(task, mode, checkpoint, memory_root, budget, progress=None, first_seed: int = LANGUAGE_SEED,
                 **overrides) -> list[dict]:
    """The remembered drink guides through the task's `guidance.choice_targets` (TASK_GUIDANCE, via
    `eval_overrides`). `first_seed` / `overrides`: as for `run_q1`."""
    env_cfg = make_env_config(task, preference_mode="hidden", **episode_length_override(budget))
    env = make_env(env_cfg)
    if mode in MEMORY_MODES:
        overrides = {"memory.text_encoder": "minilm"} | overrides  # retrieve by the instruction's text embedding
    runner = make_runner(task, checkpoint, env_cfg, mode, None, **overrides)

    def drink(env) -> dict:
        user = env.unwrapped.user
        return {"instruction": user.instruction, "choice": int(user.choice), "drink": env.unwrapped.target_drink}

    seeds = range(first_seed, first_seed + budget.language_episodes)
    return run_episodes(runner, env, mode, memory_root, seeds, progress, extra=drink)


RUNNERS = {"q1": run_q1, "q2": run_q2, "language": run_language}


def cell_size(task: str, protocol: str, budget: Budget) -> int:
    return {"q1": budget.q1_episodes_for(task), "q2": budget.q2_users * TRIALS,
            "language": budget.language_episodes}[protocol]

