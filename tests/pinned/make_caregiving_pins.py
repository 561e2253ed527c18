"""Writes tests/pinned/caregiving/: the tiny caregiving checkpoints and memories that
test_pinned_behaviour.py rolls out (`python tests/pinned/make_caregiving_pins.py` from the repository
root). Rewriting them changes the pins: record the actions again after it
(`python tests/test_pinned_behaviour.py --record`) and say why in the commit."""

import shutil
import sys
import tempfile
from pathlib import Path

import torch
from gym_caregiving.env_config import CaregivingEnvConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_ragdiff.configuration_ragdiff import RagDiffConfig
from lerobot_ragdiff.memory.build import build_memory
from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy
from lerobot_ragdiff.processor_ragdiff import make_ragdiff_pre_post_processors
from lerobot_ragdiff.recording import RecordSettings, record_dataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from test_pinned_behaviour import CAREGIVING_PINS, PINNED  # noqa: E402


def main() -> None:
    torch.set_num_threads(1)
    shutil.rmtree(PINNED / "caregiving", ignore_errors=True)
    for task, spec in CAREGIVING_PINS.items():
        with tempfile.TemporaryDirectory() as tmp:
            root, repo_id = Path(tmp) / "dataset", f"local/{task}"
            record_dataset(CaregivingEnvConfig(task=task, obs_type="environment_state_agent_pos"),
                           RecordSettings(repo_id=repo_id, root=root, episodes=3, careless_fraction=0.34, seed=0,
                                          keep_failed=True), progress=False)
            ds = LeRobotDataset(repo_id, root=root)
            features = dataset_to_policy_features(ds.meta.features)
            config = RagDiffConfig(
                device="cpu", d_model=32, n_layers=1, n_heads=2, dim_feedforward=64, horizon=8, n_action_steps=4,
                n_obs_steps=2, num_inference_steps=5, pretrained_backbone_weights=None, crop_shape=None,
                input_features={k: f for k, f in features.items() if k != "action"},
                output_features={"action": features["action"]}, **spec["policy"])
            torch.manual_seed(0)
            policy = RagDiffPolicy(config, dataset_stats=ds.meta.stats)
            pre, post = make_ragdiff_pre_post_processors(config, dataset_stats=ds.meta.stats)
            dest = PINNED / "caregiving" / task
            for part in (policy, pre, post):
                part.save_pretrained(dest / "policy")
            build_memory(policy.eval(), root, repo_id, dest / "prefmem", stride=8, copy_dataset=True)
        print(f"wrote {dest}")


if __name__ == "__main__":
    main()
