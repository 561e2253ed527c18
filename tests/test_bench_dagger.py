"""The benchmark's DAgger stage (PushT): the base's rollouts relabelled by the expert in recorders side by
side, aggregated with LeRobot's `lerobot-edit-dataset`, and a new base trained on the aggregate (one
iteration run for real; the commands of a second one)."""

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
                                 episode_length=12, dagger_iterations=1, dagger_rollouts=3,
                                 task_restart_steps=((PUSHT, 3),))
    pipeline = TaskPipeline(PUSHT, budget, tmp_path)
    pipeline._record()
    base = pipeline.dir / CHECKPOINT  # the trained base DAgger starts from: here the embedded demo one
    shutil.copytree(Path(recording.__file__).parent / "demo_assets" / "checkpoint", base)
    pipeline._dagger()
    demos = LeRobotDataset(pipeline.repo_id, root=pipeline.dataset_root)
    folder = pipeline.dir / "dagger" / "iteration_1"
    rollouts = [LeRobotDataset(f"local/dagger_1_{r}", root=folder / f"rollouts_{r}") for r in (0, 1)]
    assert [d.num_episodes for d in rollouts] == [2, 1]  # 3 rollouts in two recorders side by side
    for r, first_seed in enumerate((6000, 6500)):
        log = load_episode_log(folder / f"rollouts_{r}")
        assert log[0]["seed"] == first_seed  # never the benchmark's or validation's seeds
        assert log[0]["execution"]["dagger_policy_path"] == str(base.resolve())  # the base ran
    aggregate = LeRobotDataset(pipeline.repo_id, root=folder / "dataset")
    assert aggregate.num_episodes == demos.num_episodes + 3
    assert aggregate.num_frames == demos.num_frames + sum(d.num_frames for d in rollouts)
    assert ANNOTATION_EXECUTED in rollouts[0].features and ANNOTATION_EXECUTED not in aggregate.features
    labels = torch.stack([aggregate[i]["action"] for i in range(demos.num_frames, aggregate.num_frames)])
    expected = torch.stack([d[i]["action"] for d in rollouts for i in range(d.num_frames)])
    torch.testing.assert_close(labels, expected)  # the expert's labels, in the recorders' order
    merged_log = load_episode_log(folder / "dataset")  # the sources' records, in the merge's order
    assert [r["episode_index"] for r in merged_log] == list(range(aggregate.num_episodes))
    assert [r["length"] for r in merged_log] == [int(n) for n in aggregate.meta.episodes["length"]]
    assert [r["seed"] for r in merged_log[demos.num_episodes:]] == [6000, 6001, 6500]
    assert "execution" not in merged_log[0] and all("execution" in r for r in merged_log[demos.num_episodes:])
    trained_on = json.loads((folder / CHECKPOINT / "train_config.json").read_text())["dataset"]["root"]
    assert Path(trained_on) == folder / "dataset"
    # The warm restart: the DAgger base trained further from its weights, on its aggregate.
    pipeline._restart()
    restarted = pipeline.dir / "restart" / CHECKPOINT
    config = json.loads((restarted / "train_config.json").read_text())
    assert Path(config["policy"]["pretrained_path"]) == folder / CHECKPOINT and config["steps"] == 3
    assert Path(config["dataset"]["root"]) == folder / "dataset"
    # PushT trains with LeRobot's EMA: h_phi, and so the cells, build on the restart's average
    average = restarted.parent / "pretrained_model_ema"
    assert (average / "model.safetensors").is_file() and pipeline._trained_checkpoint == average
    # Fine-tuned, it still reads the user's statements raw: no statistics of the preference channel.
    from safetensors.torch import load_file

    (normaliser,) = restarted.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")
    assert not [k for k in load_file(normaliser) if k.startswith("observation.preference.")]
    assert [k for k in load_file(normaliser) if k.startswith("observation.state.")]
    args = pipeline.step_fit_args()
    assert "--policy.path=" + str(average) in args
    # h_phi's forces are capped at the demonstrations' highest, not at the aggregate's (rollouts' spikes)
    force_max = float(demos.meta.stats["observation.force"]["max"].max())
    assert f"--rollout_force_cap={force_max}" in args and pipeline.demonstrations_force_max() == force_max
    # A rerun recomputes nothing; a step killed halfway runs again from scratch.
    weights = folder / CHECKPOINT / "model.safetensors"
    stamp = weights.stat().st_mtime_ns
    pipeline._dagger()
    assert weights.stat().st_mtime_ns == stamp
    (folder / ".aggregate.done").unlink()
    pipeline._dagger()
    assert LeRobotDataset(pipeline.repo_id, root=folder / "dataset").num_frames == aggregate.num_frames
    assert weights.stat().st_mtime_ns == stamp


def test_a_later_iteration_runs_the_last_base_and_merges_every_iterations_labels(tmp_path, monkeypatch):
    from lerobot_ragdiff.bench import pipeline as stages

    jobs = []

    def run_side_by_side(commands, stage):  # what the stage would run, and the folders it would write
        jobs.append([args for args, _ in commands])
        for args, _ in commands:
            for arg in args:
                if arg.startswith(("--dataset.root=", "--new_root=", "--output_dir=")) and "dagger" in arg:
                    Path(arg.split("=", 1)[1]).mkdir(parents=True, exist_ok=True)

    monkeypatch.setattr(stages, "run_side_by_side", run_side_by_side)
    budget = dataclasses.replace(BUDGETS["smoke"], episode_length=None, dagger_iterations=2, dagger_rollouts=160)
    pipeline = stages.TaskPipeline(PUSHT, budget, tmp_path)
    first, second = (pipeline.dir / "dagger" / f"iteration_{k}" for k in (1, 2))
    for name in ("labels_0", "labels_1"):
        (first / name).mkdir(parents=True)
    for step in ("relabel", "aggregate", "train"):
        (first / f".{step}.done").write_text("smoke\n")
    pipeline._dagger()
    recorders, *edits, (train,) = jobs
    assert len(recorders) == 2 and len(edits) == 3  # two recorders at once; two label edits and a merge
    assert all(f"--dagger.policy_path={first / stages.CHECKPOINT}" in c for c in recorders)  # the last base runs
    assert [next(a for a in c if a.startswith("--seed=")) for c in recorders] == ["--seed=6100", "--seed=6600"]
    assert all("--episodes=80" in c and not any(a.startswith("--env.episode_length") for a in c) for c in recorders)
    roots = [pipeline.dataset_root, first / "labels_0", first / "labels_1", second / "labels_0", second / "labels_1"]
    assert "--operation.roots=[" + ",".join(map(str, roots)) + "]" in edits[-1][0]  # never a merged dataset
    assert f"--dataset.root={second / 'dataset'}" in train and f"--output_dir={second / 'train'}" in train
    assert pipeline._last_trained == second / stages.CHECKPOINT  # the warm restart (if any) starts from it


def test_a_budgets_dagger_settings_are_checked():
    for bad, message in (({"dagger_iterations": 6}, "dagger_iterations"), ({"dagger_iterations": -1}, "dagger_iterations"),
                         ({"dagger_iterations": 1, "dagger_rollouts": 0}, "dagger_rollouts"),
                         ({"dagger_iterations": 1, "dagger_rollouts": 201}, "dagger_rollouts")):
        with pytest.raises(ValueError, match=message):
            dataclasses.replace(BUDGETS["smoke"], **bad)
    from lerobot_ragdiff.bench.pipeline import TaskPipeline

    assert BUDGETS["smoke"].dagger_iterations_for("Serving-v0") == 0  # its expert cannot relabel
    with pytest.raises(ValueError, match="task_restart_steps"):
        dataclasses.replace(BUDGETS["smoke"], task_restart_steps=((PUSHT, 0),))
    with pytest.raises(ValueError, match="task_restart_steps"):
        dataclasses.replace(BUDGETS["smoke"], task_restart_steps=(("Nope", 10),))
    given = TaskPipeline(PUSHT, BUDGETS["smoke"], Path("unused"), checkpoint=Path("ckpt"))
    assert given.dagger_iterations == 0 and given.restart_steps == 0  # a given checkpoint stands in for both
    assert given._trained_checkpoint == Path("ckpt")
