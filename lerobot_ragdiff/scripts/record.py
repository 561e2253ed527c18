"""``lerobot-ragdiff-record``: record scripted-expert demonstrations of a project env as a LeRobotDataset.

Example (constrained PushT, 30 % careless demonstrations)::

    lerobot-ragdiff-record --env.type=pusht_constrained --env.obs_type=environment_state_agent_pos \\
        --episodes=100 --careless_fraction=0.3 --seed=0 \\
        --dataset.repo_id=local/pusht_constrained --dataset.root=data/pusht_constrained

Flags follow LeRobot's ``--key=value`` style (draccus); ``--help`` lists them. Every ``--env.*`` flag of
``lerobot-eval`` works here too. Any env that follows the interface of ``lerobot_ragdiff.recording``
can be recorded (``--env.type=caregiving ...``).

DAgger: ``--dagger.policy_path=outputs/train/checkpoints/last/pretrained_model`` executes that policy and
records what the expert would do at each state it visits (``--dagger.expert_fraction`` mixes in the
expert's own actions); merge the result with the demonstrations and train again.
"""


import logging
from dataclasses import dataclass, field

from draccus.utils import ParsingError
from lerobot.configs import parser
from lerobot.envs.configs import EnvConfig

from lerobot_ragdiff.recording import RecordSettings, load_episode_log, record_dataset
from lerobot_ragdiff.scripts import cli


def _register_envs() -> None:
    """Make every project env type parseable: the plugin shim, or at least our own env configs."""
    try:
        from lerobot.utils.import_utils import register_third_party_plugins

        register_third_party_plugins()
    except Exception:  # noqa: BLE001 - a broken sibling plugin must not block recording
        logging.exception("Could not import LeRobot plugins")
    import gym_pusht_constrained.env_config  # noqa: F401

    try:
        import gym_caregiving.env_config  # noqa: F401
    except ImportError:
        pass


_register_envs()


@dataclass
class RecordDatasetConfig:
    # Dataset id ('user/name'); used as the Hub repo when pushing.
    repo_id: str = "local/pusht_constrained"
    # Local folder of the dataset (default: $HF_LEROBOT_HOME/<repo_id>). Must not exist unless --resume.
    root: str | None = None
    # Finalise (close files, flush metadata) every N saved episodes: a hard kill loses at most N-1.
    checkpoint_every: int = 1
    # Threads writing PNG frames when the env renders pixels.
    image_writer_threads: int = 4
    push_to_hub: bool = False
    private: bool = False


@dataclass
class DaggerConfig:
    # A policy checkpoint (`pretrained_model` folder) whose actions are executed while the expert labels
    # the states it visits (DAgger). Every episode is saved, whatever the policy's outcome.
    policy_path: str | None = None
    # Probability that a step executes the expert's action instead of the policy's (DAgger's beta).
    expert_fraction: float = 0.0


@dataclass
class RecordConfig:
    env: EnvConfig
    dataset: RecordDatasetConfig = field(default_factory=RecordDatasetConfig)
    # Number of episodes to save.
    episodes: int = 50
    # Fraction of the saved episodes demonstrated by the careless expert (ignores the user).
    careless_fraction: float = 0.3
    # Episode k of the run resets the env with seed + k (k counts attempts, failed ones included).
    seed: int = 0
    # Save episodes whose expert did not succeed (default: drop them and try the next seed).
    keep_failed: bool = False
    # Give up after this many attempts (default 3 x episodes).
    max_attempts: int | None = None
    # Frames the expert keeps acting after the env reports success (it holds the goal), so the
    # demonstrations also show staying at the goal.
    frames_after_success: int = 0
    # Std of a perturbation added to each executed action (action units; 0: none). The dataset's `action`
    # stays the expert's, so the demonstrations show recovering from states a policy drifts into (DART).
    action_noise: float = 0.0
    # AR(1) coefficient of consecutive perturbations, in [0, 1): 0 jitters, 0.8 pushes off course for ~5 steps.
    action_noise_correlation: float = 0.0
    dagger: DaggerConfig = field(default_factory=DaggerConfig)
    # Add episodes to an existing dataset (an interrupted recording), same seeds and expert assignment.
    resume: bool = False

    def settings(self) -> RecordSettings:
        return RecordSettings(
            repo_id=self.dataset.repo_id,
            root=self.dataset.root,
            episodes=self.episodes,
            careless_fraction=self.careless_fraction,
            seed=self.seed,
            keep_failed=self.keep_failed,
            max_attempts=self.max_attempts,
            frames_after_success=self.frames_after_success,
            action_noise=self.action_noise,
            action_noise_correlation=self.action_noise_correlation,
            dagger_policy_path=self.dagger.policy_path,
            dagger_expert_fraction=self.dagger.expert_fraction,
            resume=self.resume,
            checkpoint_every=self.dataset.checkpoint_every,
            image_writer_threads=self.dataset.image_writer_threads,
            push_to_hub=self.dataset.push_to_hub,
            private=self.dataset.private,
        )


@parser.wrap()
def record(cfg: RecordConfig):
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    root = record_dataset(cfg.env, cfg.settings())
    log = load_episode_log(root)
    n = len(log)
    careful = [r for r in log if r["careful"]]
    careless = [r for r in log if not r["careful"]]

    def mean(rows, key):
        vals = [r["metrics"][key] for r in rows if r["metrics"].get(key) is not None]
        return sum(vals) / len(vals) if vals else float("nan")

    print(f"Recorded {n} episodes into {root}")
    for name, rows in (("careful", careful), ("careless", careless)):
        if rows:
            print(f"  {name:8s} n={len(rows):3d}  success={mean(rows, 'is_success'):.2f}  "
                  f"force_violation_rate={mean(rows, 'force_violation_rate'):.3f}  "
                  f"afford_violation_rate={mean(rows, 'afford_violation_rate'):.3f}")
    return root


def main():
    try:
        record()
    except ParsingError as err:  # e.g. an env config's own check of its flags
        raise cli.CLIError("lerobot-ragdiff-record", cli.parsing_error_message(err)) from None


if __name__ == "__main__":
    main()
