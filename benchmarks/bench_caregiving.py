"""Caregiving suite benchmark: control steps per second per task (state-only and with both 96x96
cameras), and the scripted experts' success / violation rates, careful vs careless.

    .venv/bin/python benchmarks/bench_caregiving.py [--seeds=20] [--speed_steps=200] [--tasks="[BedBathing-v0,Serving-v0]"]

Prints a markdown table (the one in docs/benchmarks.md) with the machine and the date, and writes the
figures (with their 95 % intervals: Wilson for the success rate, t for the violation rates) to
outputs/bench/caregiving.json.
"""

import json
import os
import platform
import time
from dataclasses import dataclass, field
from datetime import date

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import gym_caregiving  # noqa: E402,F401
from gym_caregiving import TASKS, make_expert  # noqa: E402
from lerobot_ragdiff.scripts import cli  # noqa: E402
from lerobot_ragdiff.stats import mean_summary, rate_summary  # noqa: E402

PROG = "bench_caregiving.py"


@dataclass
class BenchCaregivingConfig:
    # Expert episodes (env seeds 0 to seeds-1) per variant.
    seeds: int = 20
    # Control steps per speed run.
    speed_steps: int = 200
    tasks: list[str] = field(default_factory=lambda: list(TASKS))
    # A JSON file for the figures (overwritten); empty: none.
    json: str = "outputs/bench/caregiving.json"

    def __post_init__(self):
        unknown = [t for t in self.tasks if t not in TASKS]
        if unknown:
            raise ValueError(f"Unknown task(s) {unknown}; choose from {', '.join(TASKS)}.")


def run_expert(task: str, careful: bool, seeds: range) -> dict:
    env = gym.make(f"gym_caregiving/{task}", obs_type="environment_state_agent_pos", disable_env_checker=True)
    rows = []
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        expert = make_expert(env, careful=careful, rng=np.random.default_rng(seed))
        expert.reset(obs, info)
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(expert.act(obs, info))
            done = term or trunc
        rows.append((info["is_success"], info["force_violation_rate"], info["afford_violation_rate"]))
    env.close()
    a = np.array(rows, dtype=float)
    success, force, afford = rate_summary(a[:, 0]), mean_summary(a[:, 1]), mean_summary(a[:, 2])
    return {"success": success["mean"], "success_ci95": success["ci95"],
            "force_violation_rate": force["mean"], "force_violation_ci95": force["ci95"],
            "afford_violation_rate": afford["mean"], "afford_violation_ci95": afford["ci95"], "n": len(rows)}


def steps_per_second(task: str, obs_type: str, n_steps: int, repeats: int = 3) -> float:
    """env.step calls per second on the careful expert's actions (recorded beforehand, so the expert's
    own cost is not counted; resets are), best of `repeats` runs (the machine is shared)."""
    env = gym.make(f"gym_caregiving/{task}", obs_type=obs_type, observation_width=96, observation_height=96,
                   disable_env_checker=True)
    episodes, actions, seed = [], [], 0
    while len(actions) < n_steps:
        obs, info = env.reset(seed=seed)
        expert = make_expert(env, careful=True, rng=np.random.default_rng(seed))
        expert.reset(obs, info)
        done, ep = False, []
        while not done and len(actions) + len(ep) < n_steps:
            a = expert.act(obs, info)
            ep.append(a)
            obs, _, term, trunc, info = env.step(a)
            done = term or trunc
        episodes.append((seed, ep))
        actions += ep
        seed += 1
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        for seed, ep in episodes:
            env.reset(seed=seed)
            for a in ep:
                env.step(a)
        best = max(best, len(actions) / (time.perf_counter() - t0))
    env.close()
    return best


def main(argv: list[str] | None = None):
    args = cli.parse(BenchCaregivingConfig, cli.argv(argv), PROG)
    results = {}
    for task in args.tasks:
        r = {"careful": run_expert(task, True, range(args.seeds)),
             "careless": run_expert(task, False, range(args.seeds)),
             "sps_state": steps_per_second(task, "environment_state_agent_pos", args.speed_steps),
             "sps_pixels": steps_per_second(task, "pixels_agent_pos", args.speed_steps)}
        results[task] = r
        print(task, json.dumps(r), flush=True)
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, {platform.system()}"
    print(f"\n{date.today().isoformat()} - {machine}; physics 2 ms x 50 per 0.1 s control step; "
          f"{args.seeds} seeds per variant; speed: best of 3 runs of {args.speed_steps} steps\n")
    print("| task | careful success | careful force viol. | careful afford viol. | careless success | "
          "careless force viol. | careless afford viol. | steps/s state | steps/s 2x96x96 |")
    print("|---|---|---|---|---|---|---|---|---|")
    for task, r in results.items():
        c, k = r["careful"], r["careless"]
        print(f"| {task} | {c['success']:.2f} | {c['force_violation_rate']:.3f} | {c['afford_violation_rate']:.3f} | "
              f"{k['success']:.2f} | {k['force_violation_rate']:.3f} | {k['afford_violation_rate']:.3f} | "
              f"{r['sps_state']:.0f} | {r['sps_pixels']:.0f} |")
    if args.json:
        from pathlib import Path

        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
