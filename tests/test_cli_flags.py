"""The project's CLIs parse LeRobot-style draccus flags and refuse their earlier argparse flags with the
flag that replaced them."""

import subprocess
import sys

import pytest

from lerobot_ragdiff.scripts import cli, demo, fit_force, memory


@pytest.mark.parametrize("argv, message", [
    (["build", "--out=m"], "`--out` is now `--output_dir`"),
    (["build", "--only_careful"], "`--only_careful` is now `--only_careful=true`"),
    (["build", "--no_copy_dataset"], "`--no_copy_dataset` is now `--copy_dataset=false`"),
    (["build", "--episodes=0,1"], "`--episodes=0,1` is now `--episodes=[0,1]`"),
    (["inspect", "--path=m"], "`--path` is now `--memory.path`"),
    (["update", "--path=m", "--entry=3"], "`--path` is now `--memory.path`"),
    (["update", "--memory.path=m", "--entry=3,4"], "`--entry=3,4` is now `--entry=[3,4]`"),
    (["push", "--memory.path=m", "--repo_id=u/m", "--private"], "`--private` is now `--private=true`"),
    (["inspect"], "`--memory.path` is required"),
    (["frobnicate"], "the first word picks the subcommand"),
])
def test_memory_cli_refuses_old_flags_naming_the_new_one(argv, message):
    with pytest.raises(SystemExit) as err:
        memory.main(argv)
    assert message in str(err.value.code) and str(err.value.code).startswith("lerobot-ragdiff-memory")


def test_memory_build_flags_parse_into_its_config():
    cfg = cli.parse(memory.BuildConfig, [
        "--policy.path=ckpt", "--dataset.repo_id=local/d", "--dataset.root=data", "--output_dir=mem",
        "--episodes=[0,2]", "--memory.encoder=clip", "--memory.encoder_name=openai/clip", "--memory.index=flat",
        "--only_careful=true", "--copy_dataset=false", "--stride=2"], memory.PROG)
    cfg.validate()
    assert (cfg.policy.path, cfg.dataset.repo_id, cfg.dataset.root, cfg.output_dir) == ("ckpt", "local/d", "data", "mem")
    assert cfg.episodes == [0, 2] and cfg.stride == 2 and cfg.only_careful and not cfg.copy_dataset
    assert (cfg.memory.encoder, cfg.memory.encoder_name, cfg.memory.text_encoder) == ("clip", "openai/clip", None)
    update = cli.parse(memory.UpdateConfig, ["--memory.path=m", "--entry=[3,4]",
                                             '--preference={"force_threshold": 5}'], memory.PROG)
    assert update.entry == [3, 4] and update.preference == {"force_threshold": 5}


@pytest.mark.parametrize("flag, message", [
    ("--out=o", "`--out` is now `--output_dir`"),
    ("--checkpoint=c", "`--checkpoint` is now `--policy.path`"),
    ("--dataset_root=d", "`--dataset_root` is now `--dataset.root`"),
    ("--env_task=BedBathing", "unrecognized arguments"),
])
def test_fit_force_refuses_old_flags(flag, message, capsys):
    with pytest.raises(SystemExit) as err:
        fit_force.main([flag])
    assert message in f"{err.value.code}{capsys.readouterr().err}"


def test_demo_flags_parse_into_its_config():
    cfg = cli.parse(demo.DemoConfig, ["--train=true", "--output_dir=o", "--episodes=2", "--max_steps=50"], "demo")
    assert cfg.train and cfg.output_dir == "o" and cfg.episodes == 2 and cfg.max_steps == 50
    with pytest.raises(SystemExit, match="`--train` is now `--train=true`"):
        demo.main(["--train"])


def test_an_old_flag_exits_non_zero_with_one_line_and_no_traceback():
    proc = subprocess.run([sys.executable, "-m", "lerobot_ragdiff.scripts.memory", "build", "--out=x"],
                          capture_output=True, text=True)
    assert proc.returncode != 0
    assert proc.stderr.strip() == "lerobot-ragdiff-memory build: error: `--out` is now `--output_dir`"


def test_record_cli_names_the_renamed_state_only_mode(monkeypatch):
    from lerobot_ragdiff.scripts import record

    monkeypatch.setattr(sys, "argv", ["lerobot-ragdiff-record", "--env.type=caregiving", "--env.obs_type=state"])
    with pytest.raises(SystemExit, match="`env.obs_type=state` is now `env.obs_type=environment_state_agent_pos`"):
        record.main()
