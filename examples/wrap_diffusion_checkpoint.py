"""Steer an existing LeRobot `diffusion` (U-Net) checkpoint with value guidance, without retraining.

    .venv/bin/python examples/wrap_diffusion_checkpoint.py --policy.path=PATH_TO/pretrained_model [--episodes=3]

With no `--policy.path`, a small `diffusion` policy is first trained for a few hundred steps with the
unchanged `lerobot-train` on gym_pusht demonstrations recorded here (a few minutes on CPU). The wrapped
base supports the samplers dp, cg, sr and value; I-Atten needs cross-attention, which the U-Net lacks.
"""

import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from lerobot.envs.configs import PushtEnvConfig

from lerobot_ragdiff.configuration_ragdiff import GuidanceConfig, RagDiffConfig
from lerobot_ragdiff.env_factory import make_env, task_description
from lerobot_ragdiff.evaluation import PolicyRunner
from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy
from lerobot_ragdiff.scripts import cli
from lerobot_ragdiff.smoke_data import record_gym_pusht

REGION = {"kind": "circle", "center": [256.0, 256.0], "radius": 80.0}


def train_small_diffusion(work: Path) -> Path:
    record_gym_pusht(work / "data", "local/wrap_demo", n_episodes=10, n_steps=60)
    cmd = [str(Path(sys.executable).parent / "lerobot-train"), "--policy.type=diffusion",
           "--dataset.repo_id=local/wrap_demo", f"--dataset.root={work / 'data'}", "--policy.device=cpu",
           "--policy.push_to_hub=false", "--policy.pretrained_backbone_weights=null", "--policy.down_dims=[64,128]",
           "--policy.horizon=16", "--policy.num_inference_steps=10", "--steps=300", "--batch_size=32",
           "--save_freq=300", "--num_workers=0", "--trackio.enable=false", f"--output_dir={work / 'train'}"]
    subprocess.run(cmd, check=True, env=dict(os.environ, HF_HUB_OFFLINE="1"), capture_output=True)
    return work / "train" / "checkpoints" / "last" / "pretrained_model"


@dataclass
class PolicyPathConfig:
    # A LeRobot `diffusion` pretrained_model folder (default: train a small one first).
    path: str | None = None


@dataclass
class ExampleConfig:
    policy: PolicyPathConfig = field(default_factory=PolicyPathConfig)
    episodes: int = 3


def main(argv: list[str] | None = None):
    args = cli.parse(ExampleConfig, cli.argv(argv), "wrap_diffusion_checkpoint.py")
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = Path(args.policy.path) if args.policy.path else train_small_diffusion(Path(tmp))
        env_cfg = PushtEnvConfig(obs_type="environment_state_agent_pos", episode_length=100)
        for sampler in ("dp", "value"):
            config = RagDiffConfig(device="cpu", base_policy_path=str(checkpoint), sampler=sampler,
                                   guidance=GuidanceConfig(preference={"regions": [REGION]}, value_scale=1.0,
                                                           value_schedule="constant"))
            runner = PolicyRunner(RagDiffPolicy(config), env_cfg, pretrained_path=checkpoint)
            env = make_env(env_cfg)
            inside = []
            for seed in range(args.episodes):
                obs, _ = env.reset(seed=seed)
                runner.reset()
                for _ in range(100):
                    obs, _, terminated, truncated, _ = env.step(runner.act(obs, task_description(env)))
                    inside.append(np.linalg.norm(obs["agent_pos"] - np.array(REGION["center"])) < REGION["radius"])
                    if terminated or truncated:
                        break
            print(f"{sampler:>5}: fraction of steps inside the region to avoid = {np.mean(inside):.3f}")


if __name__ == "__main__":
    main()
