"""The benchmark's DAgger stage (PushT): the base's rollouts relabelled by the expert in recorders side by
side, aggregated with LeRobot's `lerobot-edit-dataset`, and a new base trained on the aggregate, twice."""

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch

from lerobot_ragdiff.bench.tasks import BUDGETS, PUSHT


@pytest.mark.slow
def test_dagger_relabels_the_bases_rollouts_and_trains_a_new_base_on_the_aggregate(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_ragdiff import recording
    from lerobot_ragdiff.bench.pipeline import CHECKPOINT, TaskPipeline
    from lerobot_ragdiff.recording import ANNOTATION_EXECUTED, load_episode_log

    budget = dataclasses.replace(BUDGETS["smoke"], demos=2, train_steps=4, batch_size=4, save_freq=4,
                                 episode_length=12, dagger_iterations=2, dagger_rollouts=3)
    pipeline = TaskPipeline(PUSHT, budget, tmp_path)
    pipeline._record()
    base = pipeline.dir / CHECKPOINT  # the trained base DAgger starts from: here the embedded demo one
    shutil.copytree(Path(recording.__file__).parent / "demo_assets" / "checkpoint", base)
    pipeline._dagger()
    demos = LeRobotDataset(pipeline.repo_id, root=pipeline.dataset_root)
    previous, previous_base = demos, base
    for iteration in (1, 2):
        folder = pipeline.dir / "dagger" / f"iteration_{iteration}"
        rollouts = [LeRobotDataset(f"local/dagger_{iteration}_{r}", root=folder / f"rollouts_{r}") for r in (0, 1)]
        assert [d.num_episodes for d in rollouts] == [2, 1]  # 3 rollouts in two recorders side by side
        for r, first_seed in enumerate((6000 + 100 * (iteration - 1), 6500 + 100 * (iteration - 1))):
            log = load_episode_log(folder / f"rollouts_{r}")
            assert log[0]["seed"] == first_seed  # never the benchmark's or validation's seeds
            assert log[0]["execution"]["dagger_policy_path"] == str(previous_base.resolve())  # the previous base ran
        aggregate = LeRobotDataset(pipeline.repo_id, root=folder / "dataset")
        assert aggregate.num_episodes == previous.num_episodes + 3
        assert aggregate.num_frames == previous.num_frames + sum(d.num_frames for d in rollouts)
        assert ANNOTATION_EXECUTED in rollouts[0].features and ANNOTATION_EXECUTED not in aggregate.features
        labels = torch.stack([aggregate[i]["action"] for i in range(previous.num_frames, aggregate.num_frames)])
        expected = torch.stack([d[i]["action"] for d in rollouts for i in range(d.num_frames)])
        torch.testing.assert_close(labels, expected)  # the expert's labels, in the recorders' order
        trained_on = json.loads((folder / CHECKPOINT / "train_config.json").read_text())["dataset"]["root"]
        assert Path(trained_on) == folder / "dataset"
        previous, previous_base = aggregate, folder / CHECKPOINT
    assert pipeline._trained_checkpoint == previous_base  # h_phi, and so the cells, build on the last base
    assert "--policy.path=" + str(previous_base) in pipeline.step_fit_args()
    # A rerun recomputes nothing.
    weights = sorted(pipeline.dir.glob("dagger/*/train/checkpoints/last/pretrained_model/model.safetensors"))
    stamps = {p: p.stat().st_mtime_ns for p in weights}
    pipeline._dagger()
    assert len(stamps) == 2 and {p: p.stat().st_mtime_ns for p in weights} == stamps
    (folder / ".aggregate.done").unlink()  # killed while aggregating: aggregated again, from scratch
    pipeline._dagger()
    assert LeRobotDataset(pipeline.repo_id, root=folder / "dataset").num_frames == previous.num_frames
    assert {p: p.stat().st_mtime_ns for p in weights} == stamps


def test_a_budgets_dagger_settings_are_checked():
    for bad, message in (({"dagger_iterations": 6}, "dagger_iterations"), ({"dagger_iterations": -1}, "dagger_iterations"),
                         ({"dagger_iterations": 1, "dagger_rollouts": 0}, "dagger_rollouts"),
                         ({"dagger_iterations": 1, "dagger_rollouts": 201}, "dagger_rollouts")):
        with pytest.raises(ValueError, match=message):
            dataclasses.replace(BUDGETS["smoke"], **bad)
    from lerobot_ragdiff.bench.pipeline import TaskPipeline

    assert BUDGETS["smoke"].dagger_iterations_for("Serving-v0") == 0  # its expert cannot relabel
    given = TaskPipeline(PUSHT, BUDGETS["smoke"], Path("unused"), checkpoint=Path("ckpt"))
    assert given.dagger_iterations == 0 and given.checkpoint == Path("ckpt")
