"""Draw DAgger episodes of constrained PushT: where the policy drove the agent, and what the expert
labelled at the states it visited (``lerobot-ragdiff-record --dagger.policy_path=...``).

    .venv/bin/python benchmarks/plot_dagger_labels.py --dataset.root=outputs/run_AH/dagger_6000 \
        --dataset.repo_id=local/dagger_6000 --episodes="[0,1,2]" --output=outputs/pusht_dagger_labels.png

One panel per episode: the agent's path (coloured by time), every `--every`-th frame an arrow to the
policy's executed target (grey) and to the expert's label (red), the T at the first and the last frame
(from the eight keypoints of ``observation.environment_state``), and the goal pose. Prints, over the
whole dataset, how far labels and executed targets lie from the agent and from each other.
"""

import os
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

from lerobot_ragdiff.figures import pyplot, save_figure  # noqa: E402
from lerobot_ragdiff.recording import ANNOTATION_EXECUTED  # noqa: E402
from lerobot_ragdiff.scripts import cli  # noqa: E402

PROG = "plot_dagger_labels.py"

GOAL_POSE = (256.0, 256.0, np.pi / 4)  # gym_pusht's fixed goal


def _t_outline(keypoints: np.ndarray) -> list[np.ndarray]:
    """The T's two rectangles (keypoints 0-3 and 4-7, the vertex order of PushTEnv.get_keypoints)."""
    return [keypoints[:4], keypoints[4:8]]


def _goal_keypoints() -> np.ndarray:
    """The T's keypoints at the goal pose: the env reset to it, read back from its observation."""
    from gym_pusht_constrained.env import PushTConstrainedEnv

    env = PushTConstrainedEnv(obs_type="environment_state_agent_pos", n_regions=0, max_regions=0)
    obs, _ = env.reset(seed=0, options={"reset_to_state": [100.0, 100.0, *GOAL_POSE]})
    return np.asarray(obs["environment_state"][:16]).reshape(8, 2)


def load(repo_id: str, root: Path) -> dict[str, np.ndarray]:
    """The per-frame arrays the plot and the summary read."""
    ds = LeRobotDataset(repo_id, root=root)
    if ANNOTATION_EXECUTED not in ds.features:
        raise ValueError(f"{root} has no {ANNOTATION_EXECUTED!r}: not recorded with --dagger.policy_path "
                         "(or --action_noise).")
    table = ds.hf_dataset.with_format("numpy")
    keys = ("episode_index", "observation.state", "observation.environment_state", "action", ANNOTATION_EXECUTED)
    return {k: np.asarray(table[k]) for k in keys}


def summary(arrays: dict[str, np.ndarray]) -> str:
    agent, label, executed = arrays["observation.state"], arrays["action"], arrays[ANNOTATION_EXECUTED]

    def stat(d):
        return f"median {np.median(d):.1f} px, 90th percentile {np.percentile(d, 90):.1f} px"

    return (f"{len(agent)} frames: label - agent {stat(np.linalg.norm(label - agent, axis=1))}; "
            f"executed - agent {stat(np.linalg.norm(executed - agent, axis=1))}; "
            f"label - executed {stat(np.linalg.norm(label - executed, axis=1))}")


def plot(arrays: dict[str, np.ndarray], episodes: list[int], every: int, output: Path) -> None:
    from matplotlib.patches import Polygon

    plt = pyplot()

    goal = _goal_keypoints()
    fig, axes = plt.subplots(1, len(episodes), figsize=(4.2 * len(episodes), 4.4), squeeze=False)
    for ax, episode in zip(axes[0], episodes, strict=True):
        rows = np.flatnonzero(arrays["episode_index"] == episode)
        if rows.size == 0:
            raise ValueError(f"Episode {episode} is not in the dataset.")
        agent = arrays["observation.state"][rows]
        label, executed = arrays["action"][rows], arrays[ANNOTATION_EXECUTED][rows]
        env_state = arrays["observation.environment_state"][rows].reshape(len(rows), -1, 2)
        for rect in _t_outline(goal):
            ax.add_patch(Polygon(rect, closed=True, fill=True, color="tab:green", alpha=0.15))
        for keypoints, style in ((env_state[0], ":"), (env_state[-1], "-")):
            for rect in _t_outline(keypoints):
                ax.add_patch(Polygon(rect, closed=True, fill=False, ls=style, color="k"))
        ax.scatter(agent[:, 0], agent[:, 1], c=np.arange(len(rows)), cmap="viridis", s=4)
        for i in range(0, len(rows), every):
            for target, color in ((executed[i], "0.5"), (label[i], "tab:red")):
                ax.annotate("", xy=target, xytext=agent[i],
                            arrowprops=dict(arrowstyle="->", color=color, lw=0.8))
        ax.set(xlim=(0, 512), ylim=(512, 0), aspect="equal", xticks=[], yticks=[],
               title=f"episode {episode}: {len(rows)} frames")
    fig.suptitle("DAgger: the policy's path (time: purple to yellow), its executed target (grey) and the "
                 "expert's label (red);\nthe T at the first (dotted) and last frame, the goal in green",
                 fontsize=9)
    print(f"wrote {save_figure(fig, output)}")


@dataclass
class PlotDaggerLabelsConfig:
    # `--dataset.repo_id` / `--dataset.root`: the DAgger recording.
    dataset: cli.DatasetConfig = field(default_factory=cli.DatasetConfig)
    episodes: list[int] = field(default_factory=lambda: [0, 1, 2])
    # Draw the arrows of every N-th frame.
    every: int = 10
    output: str = "outputs/bench/pusht_dagger_labels.png"

    def __post_init__(self):
        if self.dataset.root is None or self.dataset.repo_id is None:
            raise ValueError("`--dataset.root` and `--dataset.repo_id` are required.")
        if self.every <= 0:
            raise ValueError(f"`--every` must be a positive integer, got {self.every}")


def main(argv: list[str] | None = None) -> None:
    args = cli.parse(PlotDaggerLabelsConfig, cli.argv(argv), PROG, cli.RENAMED_FLAGS | {"--repo_id": "--dataset.repo_id"})
    arrays = load(args.dataset.repo_id, Path(args.dataset.root))
    print(summary(arrays))
    plot(arrays, args.episodes, args.every, Path(args.output))


if __name__ == "__main__":
    main()
