"""The benchmark's build stages for one task: record demonstrations, train the base policy with the
unchanged `lerobot-train`, train it further by DAgger (DAGGER_TASKS, when the budget says so), fit g_phi
further (FORCE_FIT_TASKS only), fit the step force model h_phi on the base's own rollouts (STEP_FIT_TASKS
only), build PrefMem. Each stage runs the project's (or LeRobot's) CLI in a subprocess, logs to
`<task dir>/logs/`, and leaves a `.done` marker, so a rerun skips finished stages and resumes an
interrupted recording or training where it stopped.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from contextlib import ExitStack
from pathlib import Path

import numpy as np
from lerobot.utils.constants import PRETRAINED_MODEL_DIR, PRETRAINED_MODEL_EMA_DIR

from ..modeling_ragdiff import OBS_FORCE
from ..recording import ANNOTATION_EXECUTED, EPISODE_LOG, write_merged_log
from .stages import StageMarkers
from .tasks import (DAGGER_RECORDERS, DEMO_FRAMES_AFTER_SUCCESS, FORCE_FIT_TASKS, LANGUAGE_TASK, STEP_FIT_SEED,
                    STEP_FIT_TASKS, TASK_GUIDANCE, Budget, dagger_seed, env_flags, eval_sampling, make_env_config,
                    policy_flags, task_slug, train_flags)

BIN = Path(sys.executable).parent
# The recorder re-opens the dataset at each checkpoint, and LeRobot reloads every episode's metadata
# to do so: at one checkpoint per episode a 400-demonstration PushT recording spends most of its time
# there. A hard kill loses at most 24 episodes; resume re-records them with the same seeds.
RECORD_CHECKPOINT_EVERY = 25
STAGES = ("record", "train", "dagger", "restart", "force_fit", "step_fit", "memory")
CHECKPOINT = Path("train") / "checkpoints" / "last" / "pretrained_model"
FITTED = Path("force_fit") / "pretrained_model"
STEP_FITTED = Path("step_fit") / "pretrained_model"


def sampling_weights(checkpoint: Path) -> Path:
    """The folder a trained checkpoint samples with: LeRobot's average of its weights
    (`pretrained_model_ema/`, beside it) where its training kept one (`--ema.type`), else the checkpoint."""
    average = checkpoint.parent / PRETRAINED_MODEL_EMA_DIR
    return average if checkpoint.name == PRETRAINED_MODEL_DIR and average.is_dir() else checkpoint


class StageError(RuntimeError):
    """A stage's subprocess failed; the message names the stage and its log."""


def run_logged(args: list[str], log: Path, stage: str) -> None:
    """Run one stage's CLI, appending its output to `log`. One torch thread unless OMP_NUM_THREADS says
    otherwise: two threads train a little faster on an idle 2-core machine, and many times slower
    while another process shares the cores."""
    run_side_by_side([(args, log)], stage)


def run_side_by_side(jobs: list[tuple[list[str], Path]], stage: str) -> None:
    """Run several CLIs at once, each appending its output to its log, as `run_logged` runs one."""
    env = dict(os.environ, HF_HUB_OFFLINE=os.environ.get("HF_HUB_OFFLINE", "1"),
               OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    with ExitStack() as logs:
        running = []
        for args, log in jobs:
            log.parent.mkdir(parents=True, exist_ok=True)
            f = logs.enter_context(log.open("a"))
            f.write(f"\n$ {' '.join(args)}\n")
            f.flush()
            running.append((subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT, env=env), log))
        failed = [str(log) for process, log in running if process.wait() != 0]
    if failed:
        raise StageError(f"{stage} failed; see {', '.join(failed)}")


def population_constraint(task: str, n_users: int = 20) -> dict:
    """The CG classifier's training-time constraint: one fixed, population-level user (CG-DP cannot
    adapt at run time, paper §V-D). Median force limit over `n_users` simulated users and the region of
    the user whose region lies nearest the mean region (a medoid), so the constraint is a real user's."""
    from ..env_factory import make_env
    from .protocols import user_preference

    env = make_env(make_env_config(task))
    prefs = [p for p in (user_preference(env, 10_000 + seed) for seed in range(n_users)) if p is not None]
    env.close()
    out: dict = {}
    limits = [p.force_threshold for p in prefs if p.force_threshold and np.isfinite(p.force_threshold)]
    if limits:
        out["force_threshold"] = float(np.median(limits))
    with_regions = [p for p in prefs if p.regions]
    if with_regions:
        def anchor(p):
            r = p.regions[0]
            return np.asarray(r.center if r.center is not None else np.add(r.start, r.end) / 2)

        mean = np.mean([anchor(p) for p in with_regions], axis=0)
        medoid = min(with_regions, key=lambda p: float(np.linalg.norm(anchor(p) - mean)))
        out["regions"] = [r.to_dict() for r in medoid.regions]
    return out


class TaskPipeline:
    """Record -> train -> (DAgger) -> (fit g_phi further) -> (fit h_phi on rollouts) -> build PrefMem for
    one task under one budget, in `root/<task>/`."""

    def __init__(self, task: str, budget: Budget, root: Path, dataset_root: Path | None = None,
                 checkpoint: Path | None = None, seed: int = 0):
        self.task, self.budget, self.seed = task, budget, seed
        self.dir = root / task_slug(task)
        self.repo_id = f"local/bench_{task_slug(task).lower()}"
        self.given_dataset, self.given_checkpoint = dataset_root, checkpoint
        self.logs = self.dir / "logs"
        self.markers = StageMarkers(self.dir, budget.name)

    @property
    def dataset_root(self) -> Path:
        return self.given_dataset or self.dir / "dataset"

    # A given checkpoint stands in for training (and DAgger) only: the fits that follow training still
    # run on it, into copies (the given folder is kept), so its cells read the force models the task's
    # guidance settings name, as a trained base's do.
    @property
    def fits_force(self) -> bool:
        """Whether g_phi is fitted further after training."""
        return self.task in FORCE_FIT_TASKS and self.budget.force_fit_steps > 0

    @property
    def fits_step_force(self) -> bool:
        """Whether h_phi is fitted on the base's rollouts after training (and g_phi's fit)."""
        return self.task in STEP_FIT_TASKS and self.budget.step_fit_rollouts > 0

    @property
    def dagger_iterations(self) -> int:
        """DAgger iterations after training (none for a given checkpoint, which stands in for them)."""
        return 0 if self.given_checkpoint is not None else self.budget.dagger_iterations_for(self.task)

    @property
    def restart_steps(self) -> int:
        """Steps of the warm restart after training and DAgger (none for a given checkpoint)."""
        return 0 if self.given_checkpoint is not None else self.budget.restart_steps_for(self.task)

    @property
    def checkpoint(self) -> Path:
        """The checkpoint PrefMem and every cell use."""
        return self.dir / STEP_FITTED if self.fits_step_force else self._trained_checkpoint

    @property
    def _trained_checkpoint(self) -> Path:
        return self.dir / FITTED if self.fits_force else self._base_checkpoint

    @property
    def _base_checkpoint(self) -> Path:
        """The base policy: the given one, or the weights to sample with (`sampling_weights`) of the warm
        restart's, the last DAgger iteration's, or the one trained on the demonstrations."""
        if self.given_checkpoint is not None:
            return self.given_checkpoint
        return sampling_weights(self.dir / "restart" / CHECKPOINT if self.restart_steps else self._last_trained)

    @property
    def _last_trained(self) -> Path:
        """The last base trained from scratch: the last DAgger iteration's, or the one on the demonstrations
        (its trained weights, which the warm restart trains further)."""
        return self._iteration_dir(self.dagger_iterations) / CHECKPOINT

    def _iteration_dir(self, iteration: int) -> Path:
        """DAgger iteration `iteration`'s folder (rollouts, labels, aggregate, training); 0: the task's."""
        return self.dir / "dagger" / f"iteration_{iteration}" if iteration else self.dir

    @property
    def memory_root(self) -> Path:
        return self.dir / "prefmem"

    def run(self, progress=None) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        self.markers.check(STAGES, self.recipe)
        for stage in STAGES:
            if progress is not None:
                progress.set_postfix_str(f"{task_slug(self.task)}: {stage}")
            self.markers.run_once(self.markers.path(stage), getattr(self, f"_{stage}"), recipe=self.recipe(stage))

    def recipe(self, stage: str) -> dict:
        """What of the budget (and of a given dataset or checkpoint) shapes `stage`'s result."""
        b, task = self.budget, self.task
        given = {"record": self.given_dataset, "train": self.given_checkpoint}
        recipes = {
            "record": {"demos": b.demos_for(task), "episode_length": b.episode_length},
            "train": {"steps": b.steps_for(task), "batch_size": b.batch_size, "policy_flags": policy_flags(task),
                      "guidance": TASK_GUIDANCE.get(task, {}),
                      **({"train_flags": train_flags(task)} if train_flags(task) else {})},
            "dagger": {"iterations": self.dagger_iterations, "rollouts": b.dagger_rollouts if self.dagger_iterations else 0},
            "restart": {"steps": self.restart_steps},
            "force_fit": {"steps": b.force_fit_steps if self.fits_force else 0},
            "step_fit": ({"rollouts": b.step_fit_rollouts, "steps": b.step_fit_steps,
                          "sampling": eval_sampling(task), "flags": STEP_FIT_TASKS[task]}
                         if self.fits_step_force else {"rollouts": 0, "steps": 0}),
            "memory": {},
        }
        if given.get(stage) is not None:  # nothing of the budget's was built: the given one is the result
            return {"given": str(given[stage])}
        return recipes[stage]

    def _record(self) -> None:
        if self.given_dataset is not None:
            return
        b = self.budget
        args = [str(BIN / "lerobot-ragdiff-record"), *env_flags(self.task), f"--episodes={b.demos_for(self.task)}",
                "--careless_fraction=0.3", f"--seed={self.seed}", f"--dataset.repo_id={self.repo_id}",
                f"--dataset.root={self.dataset_root}",
                f"--frames_after_success={DEMO_FRAMES_AFTER_SUCCESS.get(self.task, 0)}",
                f"--dataset.checkpoint_every={RECORD_CHECKPOINT_EVERY}"]
        if self.dataset_root.exists():
            args.append("--resume=true")  # an interrupted recording: repair and continue it
        run_logged(args, self.logs / "record.log", f"recording {self.task}")

    def train_args(self, dataset_root: Path | None = None, output_dir: Path | None = None) -> list[str]:
        """`lerobot-train`'s command for the base, on the demonstrations or (DAgger) on `dataset_root`."""
        steps = self.budget.steps_for(self.task)
        constraint = json.dumps(population_constraint(self.task))
        policy = [f"--policy.{k}={v}" for k, v in policy_flags(self.task).items()]
        policy += [f"--policy.guidance.{k}={json.dumps(v)}" for k, v in TASK_GUIDANCE.get(self.task, {}).items()]
        return [str(BIN / "lerobot-train"), "--policy.type=ragdiff", "--policy.device=cpu",
                "--policy.pretrained_backbone_weights=null", *policy,
                f"--policy.guidance.train_constraint={constraint}",
                *self._training_flags(dataset_root or self.dataset_root, steps, output_dir or self.dir / "train")]

    def restart_args(self) -> list[str]:
        """`lerobot-train`'s command for the warm restart: the last base trained on, from its weights and
        config, on the data it was trained on."""
        return [str(BIN / "lerobot-train"), f"--policy.path={self._last_trained}",
                *self._training_flags(self._training_data(self.dagger_iterations), self.restart_steps,
                                      self.dir / "restart" / "train")]

    def _training_data(self, iteration: int) -> Path:
        """What iteration `iteration`'s base trains on: the demonstrations (0) or DAgger's aggregate."""
        return self._iteration_dir(iteration) / "dataset" if iteration else self.dataset_root

    def _training_flags(self, dataset_root: Path, steps: int, output_dir: Path) -> list[str]:
        b = self.budget
        return [f"--dataset.repo_id={self.repo_id}", f"--dataset.root={dataset_root}", "--policy.push_to_hub=false",
                f"--steps={steps}", f"--batch_size={b.batch_size}", f"--save_freq={b.save_freq_for(self.task, steps)}",
                "--log_freq=100", f"--num_workers={b.num_workers}", f"--seed={self.seed}", "--trackio.enable=false",
                "--env_eval_freq=0", f"--output_dir={output_dir}",
                *(f"--{name}={value}" for name, value in train_flags(self.task).items())]

    def _train(self, iteration: int = 0) -> None:
        """Train the base on the demonstrations, or DAgger iteration `iteration`'s on its aggregate."""
        if self.given_checkpoint is not None:
            return
        folder = self._iteration_dir(iteration)
        name = f"dagger_{iteration}_train" if iteration else "train"
        args = self.train_args(self._training_data(iteration), folder / "train")
        self._run_training(args, folder / "train", name, f"training {self.task}" + (f" (DAgger {iteration})" if iteration else ""))

    def _restart(self) -> None:
        if self.restart_steps:
            self._run_training(self.restart_args(), self.dir / "restart" / "train", "restart",
                               f"training {self.task} further (warm restart)")

    def _run_training(self, args: list[str], out: Path, name: str, label: str) -> None:
        """Run `lerobot-train` with `args` into `out`, or resume it there from its last checkpoint."""
        last = out / CHECKPOINT.relative_to("train")
        if last.exists():  # an interrupted training: LeRobot resumes from its last checkpoint
            args = [str(BIN / "lerobot-train"), f"--config_path={last / 'train_config.json'}", "--resume=true"]
        else:
            shutil.rmtree(out, ignore_errors=True)  # a run killed before its first checkpoint
        run_logged(args, self.logs / f"{name}.log", label)

    def _dagger(self) -> None:
        """Each iteration: the previous base executes the budget's rollouts, the expert labels them, and
        a base is trained from scratch on the demonstrations plus every iteration's labels so far.
        PrefMem and the force fits keep to the demonstrations, whose executed actions are the labels."""
        for iteration in range(1, self.dagger_iterations + 1):
            folder = self._iteration_dir(iteration)
            for name, step in (("relabel", self._relabel), ("aggregate", self._aggregate), ("train", self._train)):
                self.markers.run_once(folder / f".{name}.done", step, iteration)

    def _relabel(self, iteration: int) -> None:
        """Iteration `iteration`'s rollouts of the previous base, labelled by the expert, in
        DAGGER_RECORDERS recorders side by side; a rerun resumes each."""
        folder, b = self._iteration_dir(iteration), self.budget
        policy = sampling_weights(self._iteration_dir(iteration - 1) / CHECKPOINT)
        jobs = []
        for recorder, episodes in enumerate(np.array_split(np.arange(b.dagger_rollouts), DAGGER_RECORDERS)):
            if not len(episodes):
                continue
            root = folder / f"rollouts_{recorder}"
            args = [str(BIN / "lerobot-ragdiff-record"), *env_flags(self.task), f"--episodes={len(episodes)}",
                    "--careless_fraction=0.3", f"--seed={dagger_seed(iteration, recorder)}",
                    f"--dataset.repo_id={self._rollouts_repo_id(iteration, recorder)}", f"--dataset.root={root}",
                    f"--dataset.checkpoint_every={RECORD_CHECKPOINT_EVERY}", f"--dagger.policy_path={policy}"]
            if b.episode_length is not None:
                args.append(f"--env.episode_length={b.episode_length}")
            if (root / "meta" / "info.json").exists():
                args.append("--resume=true")
            else:
                shutil.rmtree(root, ignore_errors=True)  # killed before the recorder created it
            jobs.append((args, self.logs / f"dagger_{iteration}_record_{recorder}.log"))
        run_side_by_side(jobs, f"recording DAgger rollouts {iteration} of {self.task}")

    @staticmethod
    def _rollouts_repo_id(iteration: int, recorder: int) -> str:
        return f"local/dagger_{iteration}_{recorder}"

    def _aggregate(self, iteration: int) -> None:
        """The demonstrations plus every iteration's labels so far (the executed actions dropped), merged by
        LeRobot's `lerobot-edit-dataset`. Always from these sources: LeRobot 0.7.1 cannot merge a merged
        dataset (its episodes' `meta/episodes/file_index` still name the sources' files). The aggregate's
        episode log is its sources' (`write_merged_log`), so each episode's seed and execution stay known."""
        folder = self._iteration_dir(iteration)
        log = self.logs / f"dagger_{iteration}_aggregate.log"
        edit = str(BIN / "lerobot-edit-dataset")
        for rollouts in sorted(folder.glob("rollouts_*")):
            recorder = int(rollouts.name.removeprefix("rollouts_"))
            labels = folder / f"labels_{recorder}"
            shutil.rmtree(labels, ignore_errors=True)  # an edit killed halfway
            run_logged([edit, f"--repo_id={self._rollouts_repo_id(iteration, recorder)}", f"--root={rollouts}",
                        f"--new_repo_id=local/{labels.name}", f"--new_root={labels}", "--operation.type=remove_feature",
                        f"--operation.feature_names=[{ANNOTATION_EXECUTED}]"], log, f"dropping executed actions of {rollouts}")
            if (rollouts / EPISODE_LOG).exists():  # the same episodes; LeRobot's edit drops our log
                shutil.copy(rollouts / EPISODE_LOG, labels / EPISODE_LOG)
        sources = [(self.repo_id, self.dataset_root)]
        for earlier in range(1, iteration + 1):
            sources += [(f"local/{labels.name}", labels) for labels in sorted(self._iteration_dir(earlier).glob("labels_*"))]
        shutil.rmtree(folder / "dataset", ignore_errors=True)
        run_logged([edit, f"--new_repo_id={self.repo_id}", f"--new_root={folder / 'dataset'}", "--operation.type=merge",
                    "--operation.repo_ids=[" + ",".join(repo for repo, _ in sources) + "]",
                    "--operation.roots=[" + ",".join(str(root) for _, root in sources) + "]"],
                   log, f"aggregating DAgger iteration {iteration} of {self.task}")
        write_merged_log([root for _, root in sources], folder / "dataset")

    def _force_fit(self) -> None:
        if not self.fits_force:
            return
        args = [str(BIN / "lerobot-ragdiff-fit-force"), f"--policy.path={self._base_checkpoint}",
                f"--dataset.root={self.dataset_root}", f"--output_dir={self.dir / FITTED}",
                f"--steps={self.budget.force_fit_steps}", f"--seed={self.seed}"]
        run_logged(args, self.logs / "force_fit.log", f"fitting g_phi for {self.task}")

    def step_fit_args(self) -> list[str]:
        """The `lerobot-ragdiff-fit-force --rollouts` command of the step_fit stage."""
        b = self.budget
        flags = dict(STEP_FIT_TASKS[self.task])
        if flags.get("rollout_force_cap") == "demos":
            flags["rollout_force_cap"] = self.demonstrations_force_max()
        return [str(BIN / "lerobot-ragdiff-fit-force"), f"--policy.path={self._trained_checkpoint}",
                f"--rollouts={b.step_fit_rollouts}", f"--env.task={self.task}", f"--rollout_seed={STEP_FIT_SEED}",
                *(f"--{flag}={value}" for flag, value in flags.items()),
                f"--output_dir={self.dir / STEP_FITTED}", f"--steps={b.step_fit_steps}", "--batch_size=256",
                f"--seed={self.seed}"]

    def demonstrations_force_max(self) -> float:
        """The highest force of the demonstrations (their LeRobot statistics), where h_phi's rollout forces
        are capped. `lerobot-ragdiff-fit-force`'s own "demos" reads the checkpoint's statistics, which for
        a DAgger base (or one given) hold its rollouts' spikes too, far above the demonstrations' highest
        force, so nothing would be capped."""
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

        stats = LeRobotDatasetMetadata(self.repo_id, root=self.dataset_root).stats
        if not stats or OBS_FORCE not in stats:
            raise ValueError(f"{self.dataset_root} has no `{OBS_FORCE}` statistics to cap h_phi's rollout forces at")
        return float(np.max(stats[OBS_FORCE]["max"]))

    def _step_fit(self) -> None:
        if self.fits_step_force:
            run_logged(self.step_fit_args(), self.logs / "step_fit.log", f"fitting h_phi for {self.task}")

    def _memory(self) -> None:
        shutil.rmtree(self.memory_root, ignore_errors=True)  # a build killed halfway
        args = [str(BIN / "lerobot-ragdiff-memory"), "build", f"--policy.path={self.checkpoint}",
                f"--dataset.repo_id={self.repo_id}", f"--dataset.root={self.dataset_root}",
                f"--output_dir={self.memory_root}", "--stride=4", "--only_careful=true", "--copy_dataset=false"]
        if self.task == LANGUAGE_TASK:
            args.append("--memory.text_encoder=minilm")  # instruction keys for guidance by language
        run_logged(args, self.logs / "memory.log", f"building PrefMem for {self.task}")
