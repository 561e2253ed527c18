"""End-to-end: the unchanged `lerobot-train` / `lerobot-eval` CLIs with `--policy.type=ragdiff`."""

import json

import pytest
import torch

from conftest import EVAL_RECORDING, TINY_POLICY_FLAGS, VENV_BIN, run_cli, run_lerobot_eval_many

REGION_PREFERENCE = '{"regions": [{"kind": "circle", "center": [256, 256], "radius": 60}]}'
TRAIN_FLAGS = ["--steps=4", "--batch_size=4", "--save_freq=4", "--log_freq=1", "--env_eval_freq=0",
               "--num_workers=0", "--trackio.enable=false"]


@pytest.fixture(scope="module")
def trained_checkpoint(pusht_dataset, tmp_path_factory):
    repo_id, root = pusht_dataset
    out = tmp_path_factory.mktemp("train") / "run"
    run_cli([str(VENV_BIN / "lerobot-train"), f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
             *TINY_POLICY_FLAGS, *TRAIN_FLAGS, f"--output_dir={out}",
             f"--policy.guidance.train_constraint={REGION_PREFERENCE}", "--ema.type=warmup"], cwd=root.parent)
    return out / "checkpoints" / "last" / "pretrained_model"


@pytest.mark.slow
def test_lerobot_train_writes_a_loadable_checkpoint(trained_checkpoint):
    from safetensors.torch import load_file

    from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy

    for name in ("config.json", "model.safetensors", "train_config.json", "policy_preprocessor.json",
                 "policy_postprocessor.json"):
        assert (trained_checkpoint / name).is_file(), name
    policy = RagDiffPolicy.from_pretrained(trained_checkpoint)
    saved = json.loads((trained_checkpoint / "config.json").read_text())
    assert saved["type"] == "ragdiff" and policy.config.d_model == saved["d_model"] == 32
    weights = load_file(trained_checkpoint / "model.safetensors")
    state = policy.state_dict()
    assert set(weights) == set(state)
    for key, value in weights.items():
        torch.testing.assert_close(state[key], value, rtol=0, atol=0)


@pytest.mark.slow
def test_lerobot_eval_of_the_ema_folder_samples_with_the_averaged_weights(trained_checkpoint):
    """`--ema.type` makes lerobot-train write `pretrained_model_ema/` beside `pretrained_model/`; the policy
    lerobot-eval builds from it (`make_policy` on `--policy.path`) holds the EMA's averages, not the
    trained weights."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.configs import PushtEnvConfig
    from lerobot.policies.factory import make_policy
    from safetensors import safe_open
    from safetensors.torch import load_file

    with safe_open(trained_checkpoint.parent / "training_state" / "ema_state.safetensors", "pt") as f:
        assert f.metadata()["num_updates"] == "4"  # one update per optimiser step
        averages = {name: f.get_tensor(name) for name in f.keys()}  # noqa: SIM118
    ema_folder = trained_checkpoint.parent / "pretrained_model_ema"
    policy = make_policy(PreTrainedConfig.from_pretrained(ema_folder),
                         env_cfg=PushtEnvConfig(obs_type="environment_state_agent_pos"))
    parameters = dict(policy.named_parameters())
    assert parameters.keys() == averages.keys()
    for name, average in averages.items():
        torch.testing.assert_close(parameters[name].detach().cpu(), average, rtol=0, atol=0)
    trained = load_file(trained_checkpoint / "model.safetensors")
    assert any((trained[name] - average).abs().max() > 0 for name, average in averages.items())


@pytest.mark.slow
def test_lerobot_eval_runs_the_checkpoint_on_pusht(trained_checkpoint, tmp_path):
    out = tmp_path / "eval"
    ema_folder = trained_checkpoint.parent / "pretrained_model_ema"  # what an `--ema.type` run is evaluated on
    run_cli([str(VENV_BIN / "lerobot-eval"), f"--policy.path={ema_folder}", "--env.type=pusht",
             "--env.obs_type=environment_state_agent_pos", "--env.episode_length=12", "--eval.n_episodes=1",
             "--eval.batch_size=1", EVAL_RECORDING, "--policy.device=cpu", f"--output_dir={out}"], cwd=tmp_path)
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1


@pytest.mark.slow
def test_torchrun_two_processes_double_the_effective_batch(pusht_dataset, tmp_path):
    repo_id, root = pusht_dataset

    def train(out):
        # --standalone: a rendezvous store on a free port (the default fixed port 29500 may be taken);
        # gloo on the loopback interface, so the hostname's resolution does not matter.
        return run_cli([str(VENV_BIN / "torchrun"), "--standalone", "--nproc_per_node=2", "-m",
                        "lerobot.scripts.lerobot_train", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
                        *TINY_POLICY_FLAGS, *TRAIN_FLAGS, f"--output_dir={out}"], cwd=tmp_path, timeout=240,
                       extra_env={"GLOO_SOCKET_IFNAME": "lo", "MASTER_ADDR": "127.0.0.1"})

    out = tmp_path / "ddp"
    try:
        proc = train(out)
    except AssertionError as err:
        # Once in five runs on 2026-12-16 the job hung after rank 0 had logged "End of training" and
        # written the checkpoint, in accelerate's closing barrier and process-group teardown (a known
        # gloo hang: pytorch/pytorch#75097); none hung in 30 runs on 2026-12-18. A timeout gets one more
        # try; a hang that comes back, or any error, still fails.
        if "timed out" not in str(err):
            raise
        print(f"torchrun timed out once, trying again:\n{str(err)[-2000:]}")
        out = tmp_path / "ddp_again"
        proc = train(out)
    log = proc.stdout + proc.stderr
    assert "Effective batch size: 4 x 2 dp workers x 1 grad accum = 8" in log
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()


@pytest.mark.slow
def test_memory_cli_and_lerobot_eval_in_every_sampler_mode(trained_checkpoint, pusht_dataset, tmp_path, capsys):
    from lerobot_ragdiff.scripts import memory as memory_cli

    repo_id, root = pusht_dataset
    memory = tmp_path / "prefmem"
    run_cli([str(VENV_BIN / "lerobot-ragdiff-memory"), "build", f"--policy.path={trained_checkpoint}",
             f"--dataset.repo_id={repo_id}", f"--dataset.root={root}", f"--output_dir={memory}", "--stride=5"], cwd=tmp_path)

    def inspect() -> dict:
        capsys.readouterr()
        memory_cli.main(["inspect", f"--memory.path={memory}"])
        return json.loads(capsys.readouterr().out)

    summary = inspect()
    assert summary["entries"] == 3 * 6 and summary["encoder"] == "policy"
    memory_cli.main(["update", f"--memory.path={memory}", "--entry=[0,1]", '--preference={"force_threshold": 4}'])
    summary = inspect()
    assert summary["updated_entries"] == 2 and summary["with_force_threshold"] == 2
    with pytest.raises(SystemExit) as bad:
        memory_cli.main(["update", f"--memory.path={memory}", "--entry=[0]", '--preference={"force_threshold": -4}'])
    assert "force_threshold must be a positive" in str(bad.value.code)
    assert inspect() == summary  # the rejected update stored nothing

    modes = ("dp", "cg", "sr", "iatten", "value", "ragdiff", "ragdiff_guard")
    runs = [[f"--policy.path={trained_checkpoint}", f"--policy.sampler={mode}", f"--policy.memory.path={memory}",
             f"--policy.guidance.preference={REGION_PREFERENCE}", "--env.type=pusht",
             "--env.obs_type=environment_state_agent_pos", "--env.episode_length=8", "--eval.n_episodes=1",
             "--eval.batch_size=1", EVAL_RECORDING, "--policy.device=cpu", f"--output_dir={tmp_path / f'eval_{mode}'}"]
            for mode in modes]
    run_lerobot_eval_many(runs, cwd=tmp_path)  # the seven modes in one process
    for mode in modes:
        info = json.loads((tmp_path / f"eval_{mode}" / "eval_info.json").read_text())
        assert info["overall"]["n_episodes"] == 1, mode


def test_a_timed_out_command_takes_its_children_with_it(tmp_path):
    """run_cli kills the whole process tree on a timeout, children in sessions of their own included
    (torchrun starts its ranks so): none may outlive it, nor keep it waiting on its output pipes."""
    import time

    pids = tmp_path / "children.pid"
    start = time.monotonic()
    with pytest.raises(AssertionError, match="timed out after 2 s"):
        run_cli(["bash", "-c", f"sleep 60 & echo $! > {pids}; setsid sleep 60 & echo $! >> {pids}; wait"],
                cwd=tmp_path, timeout=2)
    assert time.monotonic() - start < 30
    deadline = time.time() + 5
    alive = [int(pid) for pid in pids.read_text().split()]
    assert len(alive) == 2
    while alive and time.time() < deadline:
        alive = [pid for pid in alive if _running(pid)]
        time.sleep(0.1)
    assert not alive, f"the command's children {alive} outlived the timeout"


def _running(pid: int) -> bool:
    """Not gone, nor a zombie waiting for its new parent to reap it."""
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
