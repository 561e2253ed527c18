"""Hub round trip, offline: a policy and a memory laid out exactly as the Hub's cache lays out a
downloaded model repo and dataset repo, then loaded by repo id through huggingface_hub's real
resolution code (`HF_HUB_OFFLINE=1` resolves from the cache)."""

import os
import shutil
import subprocess
import sys

import pytest
import torch

from test_memory import random_memory
from test_policy import make_batch, make_config

COMMIT = "0123456789abcdef0123456789abcdef01234567"


def put_in_cache(cache, kind: str, repo_id: str, folder) -> None:
    """What `snapshot_download` leaves behind: <kind>s--owner--name/{refs/main, snapshots/<commit>/...}."""
    repo = cache / f"{kind}s--{repo_id.replace('/', '--')}"
    shutil.copytree(folder, repo / "snapshots" / COMMIT, ignore=shutil.ignore_patterns(".*"))
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(COMMIT)


@pytest.fixture
def hub_cache(tmp_path, monkeypatch):
    cache = tmp_path / "hub"
    cache.mkdir()
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    import huggingface_hub.constants as constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    return cache


def test_policy_and_memory_load_by_repo_id(tmp_path, hub_cache):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_ragdiff.memory.store import PrefMem
    from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy

    config = make_config()
    policy = RagDiffPolicy(config).eval()
    stats = {k: {"min": torch.zeros(3), "max": torch.ones(3)} for k in ("action",)}
    local = tmp_path / "policy"
    policy.save_pretrained(local)
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    pre.save_pretrained(local)
    post.save_pretrained(local)
    put_in_cache(hub_cache, "model", "user/ragdiff_policy", local)

    memory = random_memory(dim=config.d_model, root=tmp_path / "memory")
    memory.save()
    put_in_cache(hub_cache, "dataset", "user/ragdiff_prefmem", tmp_path / "memory")

    loaded = RagDiffPolicy.from_pretrained("user/ragdiff_policy").eval()
    for key, value in policy.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value, equal_nan=True)
    pre2, _ = make_pre_post_processors(loaded.config, pretrained_path="user/ragdiff_policy")
    assert len(pre2.steps) == len(pre.steps)
    batch = make_batch(config)
    torch.manual_seed(0)
    a = policy.predict_action_chunk(batch)
    torch.manual_seed(0)
    b = loaded.predict_action_chunk(batch)
    torch.testing.assert_close(a, b)

    pulled = PrefMem.from_pretrained("user/ragdiff_prefmem")
    assert len(pulled) == len(memory) and pulled.manifest["checksum"] == memory.manifest["checksum"]


def test_memory_cli_pull_resolves_the_dataset_repo(tmp_path, hub_cache):
    memory = random_memory(root=tmp_path / "memory")
    memory.save()
    put_in_cache(hub_cache, "dataset", "user/prefmem", tmp_path / "memory")
    env = dict(os.environ, HF_HUB_CACHE=str(hub_cache), HF_HUB_OFFLINE="1")
    proc = subprocess.run([sys.executable, "-m", "lerobot_ragdiff.scripts.memory", "pull", "--repo_id=user/prefmem"],
                          capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith(COMMIT)
    # A repo that is not there: in-process (the fixture points huggingface_hub at the same cache).
    from lerobot_ragdiff.scripts import memory as memory_cli

    with pytest.raises(SystemExit) as missing:
        memory_cli.main(["pull", "--repo_id=user/does_not_exist"])
    assert "Cannot fetch the dataset repo 'user/does_not_exist'" in str(missing.value.code)


def test_memory_cli_pull_refuses_a_revision_that_is_a_path(hub_cache):
    from lerobot_ragdiff.scripts import memory as memory_cli

    for revision in ("../../..", "/etc", "main/../../x"):
        with pytest.raises(SystemExit) as refused:
            memory_cli.main(["pull", "--repo_id=user/prefmem", f"--revision={revision}"])
        assert "is not a branch, tag or commit name" in str(refused.value.code)
