"""The scripts of benchmarks/ and `lerobot-ragdiff-bench` parse LeRobot-style draccus flags, list them
with `--help`, and refuse their earlier argparse spellings with one line naming the new flag."""

import importlib.util
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).parents[1] / "benchmarks"

# script -> (an old flag, the one line it gets)
OLD_FLAGS = {
    "bench_caregiving": (["--tasks", "Serving-v0"], "`--tasks=Serving-v0` is now `--tasks=[Serving-v0]`"),
    "bench_force_model": (["--dataset_root=d"], "`--dataset_root` is now `--dataset.root`"),
    "bench_heldout_loss": (["--episodes=0:2", "--episodes=2:3"],
                           "`--episodes=0:2` is now `--episodes=[[0,2],[2,3]]` (each split a pair [A,B])"),
    "bench_latency": (["--skip_sampler"], "`--skip_sampler` is now `--skip_sampler=true`"),
    "bench_policy": (["--out=p.json"], "`--out` is now `--output`"),
    "bench_pusht_constrained": (["--out=o"], "`--out` is now `--output_dir`"),
    "bench_pusht_knn": (["--dataset_root=d"], "`--dataset_root` is now `--dataset.root`"),
    "bench_step_force_model": (["--task=Serving", "--limits=1,2"], "`--limits=1,2` is now `--limits=[1,2]`"),
    "bench_validation": (["--task=Serving", "--checkpoint=c"], "`--checkpoint` is now `--policy.path`"),
    "plot_dagger_labels": (["--repo_id=r"], "`--repo_id` is now `--dataset.repo_id`"),
}


def benchmark_script(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_benchmark_script_is_covered():
    scripts = {p.stem for p in BENCHMARKS.glob("*.py") if "def main(" in p.read_text()}
    assert scripts == set(OLD_FLAGS)


@pytest.mark.parametrize("name", sorted(OLD_FLAGS))
def test_benchmark_script_refuses_its_old_flag_and_lists_the_new_ones(name, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # as when run as a script: its helpers (timing.py) import
    module = benchmark_script(name)
    argv, message = OLD_FLAGS[name]
    with pytest.raises(SystemExit) as err:
        module.main(argv)
    assert str(err.value.code) == f"{name}.py: error: {message}"
    with pytest.raises(SystemExit) as err:
        module.main(["--help"])
    assert err.value.code == 0 and "usage:" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--tasks=Serving", "--checkpoint=c"], "`--checkpoint` is now `--policy.path`"),
    (["--tasks=Serving", "--dataset_root=d"], "`--dataset_root` is now `--dataset.root`"),
    (["--videos"], "`--videos` is now `--videos=true`"),
])
def test_bench_refuses_old_flags_naming_the_new_one(argv, message):
    from lerobot_ragdiff.scripts import bench

    with pytest.raises(SystemExit) as err:
        bench.main(argv)
    assert str(err.value.code) == f"lerobot-ragdiff-bench: error: {message}"


def test_bench_flags_parse_into_its_config(tmp_path):
    from lerobot_ragdiff.scripts import bench, cli

    cfg = cli.parse(bench.BenchConfig, ["--tasks=Serving", f"--dataset.root={tmp_path}", f"--policy.path={tmp_path}",
                                        "--report_only=true", f"--output_dir={tmp_path}"], bench.PROG)
    assert (cfg.dataset.root, cfg.policy.path, cfg.report_only) == (str(tmp_path), str(tmp_path), True)
    with pytest.raises(SystemExit) as err:
        bench.main(["--help"])
    assert err.value.code == 0
