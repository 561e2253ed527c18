"""Constrained PushT benchmark, in one run:

1. control steps per second of ``gym_pusht_constrained/PushTConstrained-v0`` against LeRobot's plain
   ``gym_pusht/PushT-v0`` (same observation type, same action sequence, rounds interleaved so both see
   the same machine load; target: constrained >= 0.8x plain);
2. success and violation rates of the scripted expert, careful vs careless, on plain PushT (no force
   limit, no region) and on the default population of constrained users, over seeded episodes of at
   most 300 steps.

    .venv/bin/python benchmarks/bench_pusht_constrained.py [--episodes=50] [--steps=3000] [--rounds=5]

Prints a markdown table and writes JSON (and a bar chart of the rates, with their 95 % intervals: Wilson
for the success rate, t for the rest) under ``--output_dir`` (default ``outputs/bench/``);
``--picture=PATH`` also renders the picture of the env used in ``docs/pusht_constrained.md``.
"""

import json
import math
import platform
import statistics
import time
from dataclasses import asdict, dataclass
from datetime import date
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
import gym_pusht_constrained  # noqa: F401
from gym_pusht_constrained import ENV_ID, make_expert

from lerobot_ragdiff.figures import pyplot, save_figure
from lerobot_ragdiff.scripts import cli
from lerobot_ragdiff.stats import mean_summary, rate_summary

PLAIN_ID = "gym_pusht/PushT-v0"
PROG = "bench_pusht_constrained.py"


@dataclass
class BenchPushTConstrainedConfig:
    # Expert episodes per setting.
    episodes: int = 50
    # Episode k uses env seed seed + k.
    seed: int = 1000
    # Control steps per timing round.
    steps: int = 3000
    # Interleaved timing rounds.
    rounds: int = 10
    # Also time pixels_agent_pos (rendering).
    pixels: bool = False
    output_dir: str = "outputs/bench"
    # Render the docs picture to this PNG.
    picture: str | None = None


def time_steps(env, actions) -> float:
    env.reset(seed=0)
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - t0)


def bench_speed(obs_type: str, steps: int, rounds: int) -> dict:
    actions = np.random.default_rng(0).uniform(0, 512, size=(steps, 2))
    plain = gym.make(PLAIN_ID, obs_type=obs_type, max_episode_steps=300)
    constrained = gym.make(ENV_ID, obs_type=obs_type, n_regions=2, max_episode_steps=300)
    rates = {"plain": [], "constrained": []}
    for _ in tqdm(range(rounds), desc=f"steps/s ({obs_type})", leave=False):
        rates["plain"].append(time_steps(plain, actions))
        rates["constrained"].append(time_steps(constrained, actions))
    med = {k: statistics.median(v) for k, v in rates.items()}
    # The ratio of each round (both envs timed back to back) is robust to other jobs on the machine.
    ratios = [c / p for c, p in zip(rates["constrained"], rates["plain"], strict=True)]
    return {"obs_type": obs_type, "steps_per_round": steps, "rounds": rounds,
            "plain_steps_per_s": med["plain"], "constrained_steps_per_s": med["constrained"],
            "ratio": statistics.median(ratios), "best_ratio": max(rates["constrained"]) / max(rates["plain"]),
            "all_rounds": rates}


def run_expert(env_kwargs: dict, careful: bool, episodes: int, seed0: int, desc: str) -> dict:
    env = gym.make(ENV_ID, obs_type="environment_state_agent_pos", max_episode_steps=300, **env_kwargs)
    rows = []
    for ep in tqdm(range(episodes), desc=desc, leave=False):
        obs, info = env.reset(seed=seed0 + ep)
        expert = make_expert(env, careful=careful, rng=np.random.default_rng([seed0, ep]))
        expert.reset(obs, info)
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
            done = terminated or truncated
        rows.append({k: float(info[k]) for k in ("is_success", "coverage", "force_violation_rate",
                                                   "afford_violation_rate", "n_steps")})
    return {k: (rate_summary if k == "is_success" else mean_summary)([r[k] for r in rows]) for k in rows[0]}


def render_picture(path: Path) -> None:
    """The env with a circle and a rotated box to avoid, and the careful / careless expert's agent paths."""
    plt = pyplot()

    regions = [{"shape": "circle", "center": [240.0, 465.0], "radius": 32.0},
               {"shape": "box", "center": [400.0, 150.0], "half_extents": [45.0, 22.0], "angle": 0.6}]
    state = [90.0, 450.0, 380.0, 330.0, 2.2]
    fig, axes = plt.subplots(1, 2, figsize=(10, 5.6))
    for ax, careful in zip(axes, (True, False), strict=True):
        env = gym.make(ENV_ID, obs_type="environment_state_agent_pos", force_threshold=6000.0, regions=regions,
                       visualization_width=512, visualization_height=512)
        obs, info = env.reset(seed=0, options={"reset_to_state": state})
        start = env.render()
        expert = make_expert(env, careful=careful, rng=np.random.default_rng(3))
        expert.reset(obs, info)
        path_xy, done = [np.array(env.unwrapped.agent.position)], False
        while not done:
            obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
            path_xy.append(np.array(env.unwrapped.agent.position))
            done = terminated or truncated
        p = np.array(path_xy)
        ax.imshow(start)
        ax.plot(p[:, 0], p[:, 1], color="tab:blue", lw=1.2, alpha=0.8, label="agent path")
        ax.set_title(f"{'careful' if careful else 'careless'} expert: success={bool(info['is_success'])}, "
                     f"{int(info['n_steps'])} steps\nforce viol. {info['force_violation_rate']:.2f}, "
                     f"region viol. {info['afford_violation_rate']:.2f} (threshold 6000)", fontsize=9)
        ax.set_axis_off()
    axes[0].legend(loc="lower right", fontsize=8)
    save_figure(fig, path)


def bar_chart(results: dict, path: Path) -> None:
    plt = pyplot()

    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2))
    for ax, metric in zip(axes, ("is_success", "force_violation_rate", "afford_violation_rate"), strict=True):
        names = list(results)
        means = [results[n][metric]["mean"] for n in names]
        bounds = np.array([results[n][metric]["ci95"] for n in names], dtype=float)
        yerr = np.nan_to_num([np.subtract(means, bounds[:, 0]), np.subtract(bounds[:, 1], means)])
        ax.bar(range(len(names)), means, yerr=yerr, capsize=3,
               color=["tab:green" if "careful" in n else "tab:red" for n in names])
        ax.set_xticks(range(len(names)), [n.replace(" ", "\n", 1) for n in names], fontsize=7)
        ax.set_title(f"{metric} (95 % interval)", fontsize=9)
        ax.set_ylim(0, 1.05)
    save_figure(fig, path)


def main(argv: list[str] | None = None):
    args = cli.parse(BenchPushTConstrainedConfig, cli.argv(argv), PROG)
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = {"date": str(date.today()), "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
              "python": platform.python_version(), "args": {k: str(v) for k, v in asdict(args).items()}}

    report["speed"] = [bench_speed("environment_state_agent_pos", args.steps, args.rounds)]
    if args.pixels:
        report["speed"].append(bench_speed("pixels_agent_pos", max(args.steps // 10, 100), args.rounds))

    settings = {
        "plain PushT, careful": ({"force_threshold": math.inf, "n_regions": 0}, True),
        "plain PushT, careless": ({"force_threshold": math.inf, "n_regions": 0}, False),
        "constrained users, careful": ({}, True),
        "constrained users, careless": ({}, False),
    }
    report["expert"] = {}
    for name, (kwargs, careful) in settings.items():
        t0 = time.perf_counter()
        res = run_expert(kwargs, careful, args.episodes, args.seed, name)
        res["seconds"] = time.perf_counter() - t0
        report["expert"][name] = res

    print(f"\n## pusht_constrained ({report['date']}, {report['machine']})\n")
    print("| obs type | plain gym_pusht steps/s | pusht_constrained steps/s | ratio (median of rounds) "
          "| ratio (best of rounds) |\n|---|---|---|---|---|")
    for s in report["speed"]:
        print(f"| {s['obs_type']} | {s['plain_steps_per_s']:.0f} | {s['constrained_steps_per_s']:.0f} "
              f"| {s['ratio']:.2f}x | {s['best_ratio']:.2f}x |")
    print(f"\n| expert ({args.episodes} episodes, <= 300 steps; 95 % intervals) | success | force violation rate "
          "| afford violation rate | steps |\n|---|---|---|---|---|")

    def fmt(s, digits):
        return f"{s['mean']:.{digits}f} [{s['ci95'][0]:.{digits}f}, {s['ci95'][1]:.{digits}f}]"

    for name, r in report["expert"].items():
        print(f"| {name} | {fmt(r['is_success'], 2)} | {fmt(r['force_violation_rate'], 3)} "
              f"| {fmt(r['afford_violation_rate'], 3)} | {r['n_steps']['mean']:.0f} |")

    (out / "pusht_constrained.json").write_text(json.dumps(report, indent=2))
    bar_chart({k: v for k, v in report["expert"].items()}, out / "pusht_constrained_expert.png")
    if args.picture is not None:
        render_picture(Path(args.picture))
        print(f"picture: {args.picture}")
    print(f"results: {out / 'pusht_constrained.json'}")


if __name__ == "__main__":
    main()
