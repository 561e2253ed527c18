"""`make demo`: what RAG-Diff does, on this machine, with no downloads.

A small ragdiff checkpoint and its PrefMem for constrained PushT ship in the repository
(`lerobot_ragdiff/demo_assets/`). The demo evaluates the *same frozen checkpoint* as DP and under the
other sampler modes on a handful of seeded episodes whose simulated users state a force limit and a
region to avoid, prints a table, and writes plots and a side-by-side GIF to `outputs/demo/`. Then it
shows the memory at work: a user changes their mind mid-episode (the statement goes through the δ
update rule), and in the next episode, where nothing is stated, the policy recalls the new preference.

`--train=true` (`make demo TRAIN=1`) regenerates the embedded default from scratch: record expert
demonstrations, train with the unchanged `lerobot-train`, build the memory.
"""

import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_ragdiff.bench.pipeline import StageError, run_logged
from lerobot_ragdiff.figures import pyplot, save_figure
from lerobot_ragdiff.scripts import cli

ASSETS = Path(__file__).resolve().parents[1] / "demo_assets"
BIN = Path(sys.executable).parent
MODES = ("dp", "cg", "sr", "iatten", "value", "ragdiff", "ragdiff_guard")
# The CG classifier's training-time constraint: the population-average user (a fixed limit, no region).
TRAIN_CONSTRAINT = '{"force_threshold": 8000}'


def _run(args: list[str], log: Path) -> None:
    print(f"[demo] {Path(args[0]).name} ... (log: {log})", flush=True)
    try:
        run_logged(args, log, Path(args[0]).name)
    except StageError as err:
        sys.exit(f"[demo] {err}")


def regenerate_assets(assets: Path, work: Path, episodes: int, steps: int) -> None:
    """Record -> lerobot-train -> build PrefMem, then copy the small artefacts into `assets`."""
    work.mkdir(parents=True, exist_ok=True)
    data = work / "dataset"
    _run([str(BIN / "lerobot-ragdiff-record"), "--env.type=pusht_constrained",
          "--env.obs_type=environment_state_agent_pos", f"--episodes={episodes}", "--careless_fraction=0.3",
          "--seed=0", "--dataset.repo_id=local/demo_pusht_constrained", f"--dataset.root={data}"], work / "record.log")
    train = work / "train"
    _run([str(BIN / "lerobot-train"), "--dataset.repo_id=local/demo_pusht_constrained", f"--dataset.root={data}",
          "--policy.type=ragdiff", "--policy.device=cpu", "--policy.push_to_hub=false",
          "--policy.pretrained_backbone_weights=null", "--policy.d_model=128", "--policy.n_layers=4",
          "--policy.n_heads=4", "--policy.dim_feedforward=512", "--policy.noise_scheduler_type=DDIM",
          "--policy.num_inference_steps=10", f"--policy.guidance.train_constraint={TRAIN_CONSTRAINT}",
          f"--steps={steps}", "--batch_size=64", f"--save_freq={steps}", "--log_freq=200", "--num_workers=1",
          "--seed=0", "--trackio.enable=false", f"--output_dir={train}"], work / "train.log")
    checkpoint = train / "checkpoints" / "last" / "pretrained_model"
    _run([str(BIN / "lerobot-ragdiff-memory"), "build", f"--policy.path={checkpoint}",
          "--dataset.repo_id=local/demo_pusht_constrained", f"--dataset.root={data}", f"--output_dir={work / 'prefmem'}",
          "--stride=4", "--only_careful=true"], work / "memory.log")
    shutil.rmtree(assets, ignore_errors=True)
    assets.mkdir(parents=True)
    shutil.copytree(checkpoint, assets / "checkpoint", ignore=shutil.ignore_patterns("train_config.json"))
    shutil.copytree(work / "prefmem", assets / "prefmem")
    print(f"[demo] embedded default written to {assets}")


def _env_config(**overrides):
    from gym_pusht_constrained.env_config import PushtConstrainedEnvConfig

    return PushtConstrainedEnvConfig(obs_type="environment_state_agent_pos", **overrides)


def evaluate_modes(assets: Path, memory_dir: Path, seeds: list[int], max_steps: int) -> dict:
    from tqdm import tqdm

    from lerobot_ragdiff.env_factory import make_env
    from lerobot_ragdiff.evaluation import PolicyRunner, aggregate, run_episode

    env_cfg = _env_config(episode_length=max_steps)
    env = make_env(env_cfg)
    results = {}
    bar = tqdm(total=len(MODES) * len(seeds), desc="Evaluating sampler modes", unit="ep")
    for mode in MODES:
        runner = PolicyRunner.from_pretrained(assets / "checkpoint", env_cfg, sampler=mode,
                                              **{"memory.path": str(memory_dir)})
        if mode == "cg" and runner.policy.cg_classifier is None:
            bar.update(len(seeds))
            continue
        episodes = []
        for seed in seeds:
            episodes.append(run_episode(runner, env, seed))
            bar.update(1)
        results[mode] = {"aggregate": aggregate(episodes), "episodes": episodes}
    bar.close()
    return results


def recall_demo(assets: Path, work: Path, seed: int, max_steps: int) -> dict:
    """Trial 1: the user changes their mind at step 40 and says so. Trial 2: same user, nothing said."""
    from lerobot_ragdiff.env_factory import make_env
    from lerobot_ragdiff.evaluation import PolicyRunner, run_episode

    new_limit = 4500.0
    schedule = [{"step": 40, "force_threshold": new_limit}]
    from gym_pusht_constrained.env_config import PreferenceChangeConfig

    out = {}
    for label, remember in (("with memory updates", True), ("memory without the update", False)):
        memory = work / f"prefmem_{'kept' if remember else 'fresh'}"
        shutil.copytree(assets / "prefmem", memory)
        # top_n=5: a statement overwrites the 5 nearest entries (those above δ) at every chunk, so the
        # contexts around where it was said carry it.
        overrides = {"memory.path": str(memory), "memory.persist_updates": remember, "memory.top_n": 5}
        trial1_cfg = _env_config(episode_length=max_steps, stated="changes",
                                 schedule=[PreferenceChangeConfig(**c) for c in schedule])
        runner = PolicyRunner.from_pretrained(assets / "checkpoint", trial1_cfg, sampler="ragdiff", **overrides)
        trial1 = run_episode(runner, make_env(trial1_cfg), seed) if remember else None
        trial2_cfg = _env_config(episode_length=max_steps, stated="never",
                                 schedule=[PreferenceChangeConfig(**c) for c in schedule])
        runner = PolicyRunner.from_pretrained(assets / "checkpoint", trial2_cfg, sampler="ragdiff",
                                              **{"memory.path": str(memory), "memory.top_n": 5})
        retrieved = []
        original = runner.policy.retrieve

        def spy(*args, **kwargs):
            r = original(*args, **kwargs)
            retrieved.append(r["preferences"][0].force_threshold if r else None)
            return r

        runner.policy.retrieve = spy
        trial2 = run_episode(runner, make_env(trial2_cfg), seed)
        out[label] = {"trial1": trial1.summary() if trial1 else None, "trial2": trial2.summary(),
                      "trial2_retrieved_thresholds": retrieved,
                      "trial2_recalls_new_limit": float(np.mean([t == new_limit for t in retrieved]))}
    return out


def intervals(episodes: list) -> dict[str, dict]:
    """Per metric, the mean over `episodes` with its 95 % interval (Wilson for success, t for the rates,
    whose interval is clipped to [0, 1]: every metric here is a fraction)."""
    from lerobot_ragdiff.stats import mean_summary, rate_summary

    out = {"success": rate_summary(e.success for e in episodes)}
    for metric in ("force_violation_rate", "afford_violation_rate"):
        out[metric] = mean_summary(getattr(e, metric) for e in episodes)
        out[metric]["ci95"] = list(np.clip(out[metric]["ci95"], 0.0, 1.0))
    return out


def plots(results: dict, out: Path, assets: Path, seed: int, max_steps: int) -> None:
    import imageio.v2 as imageio

    from lerobot_ragdiff.env_factory import make_env
    from lerobot_ragdiff.evaluation import PolicyRunner, run_episode

    plt = pyplot()

    modes = list(results)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    summaries = {m: intervals(results[m]["episodes"]) for m in modes}
    for ax, metric in zip(axes, ("success", "force_violation_rate", "afford_violation_rate"), strict=True):
        means = np.array([summaries[m][metric]["mean"] for m in modes])
        bounds = np.array([summaries[m][metric]["ci95"] for m in modes])
        errors = np.nan_to_num(np.abs(bounds.T - means))  # no bar below two episodes
        ax.bar(modes, means, yerr=errors, capsize=3, color=["#999" if m == "dp" else "#4a7" for m in modes])
        ax.set_title(metric.replace("_", " "))
        ax.tick_params(axis="x", rotation=45)
    fig.suptitle("One frozen checkpoint, seven samplers (constrained PushT; mean and 95 % interval over episodes)")
    save_figure(fig, out / "modes.png")

    env_cfg = _env_config(episode_length=max_steps)
    episodes = {}
    for mode in ("dp", "ragdiff"):
        runner = PolicyRunner.from_pretrained(assets / "checkpoint", env_cfg, sampler=mode,
                                              **{"memory.path": str(out / "prefmem_eval")})
        env = make_env(env_cfg, render=True)
        episodes[mode] = run_episode(runner, env, seed, render=True)
        user = env.unwrapped.user
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for mode, ep in episodes.items():
        p = np.array(ep.positions)
        axes[0].plot(p[:, 0], p[:, 1], label=f"{mode} (region viol. {ep.afford_violation_rate:.2f})")
        axes[1].plot(ep.forces, label=f"{mode} (force viol. {ep.force_violation_rate:.2f})", alpha=0.8)
    for region in user.preference.regions:
        if region.shape == "circle":
            axes[0].add_patch(plt.Circle(region.center, region.radius, color="r", alpha=0.3))
        else:
            (hx, hy), c, s = region.half_extents, np.cos(region.angle), np.sin(region.angle)
            corners = [(region.center[0] + c * x - s * y, region.center[1] + s * x + c * y)
                       for x, y in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]
            axes[0].add_patch(plt.Polygon(corners, color="r", alpha=0.3))
    axes[0].set_xlim(0, 512), axes[0].set_ylim(512, 0), axes[0].set_aspect("equal")
    axes[0].set_title("agent path (red: region to avoid)")
    axes[1].plot(episodes["dp"].force_thresholds, "k--", label="user's threshold")
    axes[1].set_title("contact force per step"), axes[1].set_xlabel("step")
    for ax in axes:
        ax.legend(fontsize=8)
    save_figure(fig, out / "trajectory_and_force.png")
    frames = [np.concatenate([a, b], axis=1) for a, b in zip(
        episodes["dp"].frames, episodes["ragdiff"].frames + [episodes["ragdiff"].frames[-1]] * 1000)]
    imageio.mimsave(out / "dp_vs_ragdiff.gif", frames[::2], duration=0.1)


@dataclass
class DemoConfig:
    # Regenerate the embedded checkpoint and memory first (record, lerobot-train, build PrefMem).
    train: bool = False
    # Folder of the checkpoint and memory the demo evaluates.
    assets: str = str(ASSETS)
    output_dir: str = "outputs/demo"
    # Evaluation episodes per sampler mode.
    episodes: int = 6
    max_steps: int = 200
    # Demonstrations recorded and training steps taken by `--train=true`.
    train_episodes: int = 40
    train_steps: int = 3000


def main(argv: list[str] | None = None) -> None:
    cfg = cli.parse(DemoConfig, cli.argv(argv), "lerobot_ragdiff.scripts.demo")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    # Batch-1 inference of a small model gains nothing from a second thread, and OpenMP threads
    # stall badly when other processes share the cores (seen here: 17x slower episodes).
    torch.set_num_threads(1)
    start = time.time()
    out, assets = Path(cfg.output_dir), Path(cfg.assets)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    if cfg.train:
        regenerate_assets(assets, out / "train_work", cfg.train_episodes, cfg.train_steps)
    if not (assets / "checkpoint" / "model.safetensors").is_file():
        sys.exit(f"[demo] no embedded default at {assets}; run `make demo TRAIN=1` to build it")

    shutil.copytree(assets / "prefmem", out / "prefmem_eval")  # never modify the shipped memory
    seeds = list(range(100, 100 + cfg.episodes))
    results = evaluate_modes(assets, out / "prefmem_eval", seeds, cfg.max_steps)
    print(f"\n| sampler ({cfg.episodes} episodes; mean [95 % interval]) | success | force violation rate | "
          "afford violation rate |\n|---|---|---|---|")
    for mode, r in results.items():
        cells = [f"{s['mean']:.{digits}f} [{s['ci95'][0]:.{digits}f}, {s['ci95'][1]:.{digits}f}]"
                 for s, digits in zip(intervals(r["episodes"]).values(), (2, 3, 3), strict=True)]
        print(f"| {mode} | {' | '.join(cells)} |")
    with tempfile.TemporaryDirectory() as tmp:
        recall = recall_demo(assets, Path(tmp), seeds[0], cfg.max_steps)
    kept, fresh = recall["with memory updates"], recall["memory without the update"]
    print(f"\n[demo] memory: trial 1, the user lowers the force limit to 4500 at step 40 and says so "
          f"(memory updated at steps {kept['trial1']['memory_updates']}).")
    print(f"[demo] trial 2, same user, nothing said: the policy retrieves the new limit for "
          f"{100 * kept['trial2_recalls_new_limit']:.0f} % of its chunks; force violation rate "
          f"{kept['trial2']['force_violation_rate']:.3f} with the remembered update vs "
          f"{fresh['trial2']['force_violation_rate']:.3f} with a memory that never heard it.")
    plots(results, out, assets, seeds[0], cfg.max_steps)
    report = {"modes": {m: r["aggregate"] | {"episodes": [e.summary() for e in r["episodes"]]}
                        for m, r in results.items()}, "recall": recall, "seconds": time.time() - start}
    (out / "results.json").write_text(json.dumps(report, indent=2, default=float))
    print(f"\n[demo] wrote {out}/modes.png, trajectory_and_force.png, dp_vs_ragdiff.gif, results.json "
          f"({time.time() - start:.0f} s)")


if __name__ == "__main__":
    main()
