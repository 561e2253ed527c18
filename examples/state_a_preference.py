"""Load a ragdiff policy, attach a PrefMem, state a preference at run time, and run an episode.

    .venv/bin/python examples/state_a_preference.py [--policy.path=PATH_OR_REPO_ID] [--memory.path=PATH_OR_REPO_ID]
        [--seed=7] [--steps=150]

Defaults to the embedded demo checkpoint and memory (constrained PushT). The memory is copied to a
temporary folder first, so the run's preference updates never touch the original.
"""

import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from gym_pusht_constrained.env_config import PushtConstrainedEnvConfig

from lerobot_ragdiff.env_factory import make_env, task_description
from lerobot_ragdiff.evaluation import PolicyRunner
from lerobot_ragdiff.memory.store import PrefMem
from lerobot_ragdiff.scripts import cli
from lerobot_ragdiff.scripts.demo import ASSETS


@dataclass
class PathConfig:
    path: str = ""


@dataclass
class ExampleConfig:
    # A ragdiff checkpoint: a local pretrained_model folder or a Hub repo id.
    policy: PathConfig = field(default_factory=lambda: PathConfig(str(ASSETS / "checkpoint")))
    # A PrefMem: a local folder or a Hub dataset repo id.
    memory: PathConfig = field(default_factory=lambda: PathConfig(str(ASSETS / "prefmem")))
    seed: int = 7
    steps: int = 150


def main(argv: list[str] | None = None):
    args = cli.parse(ExampleConfig, cli.argv(argv), "state_a_preference.py",
                     cli.RENAMED_FLAGS | {"--policy": "--policy.path", "--memory": "--memory.path"})

    env_cfg = PushtConstrainedEnvConfig(obs_type="environment_state_agent_pos", episode_length=args.steps,
                                        stated="never")  # a silent user: we state the preference ourselves
    runner = PolicyRunner.from_pretrained(args.policy.path, env_cfg, sampler="ragdiff")
    with tempfile.TemporaryDirectory() as tmp:
        memory = PrefMem.from_pretrained(args.memory.path)
        shutil.copytree(memory.root, Path(tmp) / "prefmem")
        runner.policy.attach_memory(PrefMem.load(Path(tmp) / "prefmem"))
        print(f"memory: {len(runner.policy.memory)} entries, index {runner.policy.memory.index_kind}")

        env = make_env(env_cfg)
        obs, info = env.reset(seed=args.seed)
        runner.reset()
        for step in range(args.steps):
            if step == 30:
                # The user speaks: "keep the push gentle, and stay out of the top-left corner".
                record = runner.policy.update_preference({
                    "force_threshold": 4000.0,
                    "regions": [{"kind": "box", "center": [96.0, 96.0], "half_extents": [64.0, 64.0]}]})
                print(f"step {step}: preference stated -> memory {record['action']} "
                      f"(similarity {record['similarity']:.3f}, entries {record['indices']})")
            obs, _, terminated, truncated, info = env.step(runner.act(obs, task_description(env)))
            if step % 10 == 0 and runner.policy.last_retrieval:
                top = runner.policy.last_retrieval
                print(f"step {step:3d}: force {info['force']:8.0f}  retrieved entry {int(top['indices'][0, 0])} "
                      f"(similarity {float(top['scores'][0, 0]):.3f})")
            if terminated or truncated:
                break
        print(f"success={info['is_success']} coverage={info.get('coverage', 0):.2f} "
              f"force_violation_rate={info['force_violation_rate']:.3f} "
              f"afford_violation_rate={info['afford_violation_rate']:.3f}")


if __name__ == "__main__":
    main()
