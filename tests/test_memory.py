"""PrefMem: δ update rule, atomic persistence, FAISS vs exact, errors, and the policy integration."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch

from conftest import tiny_dataset_policy_config, tiny_env_state_policy

from lerobot_ragdiff.configuration_ragdiff import MemoryConfig
from lerobot_ragdiff.memory.index import ExactIndex, FaissIndex
from lerobot_ragdiff.memory.store import PrefMemError, PrefMem
from lerobot_ragdiff.preferences import Preference, Region


def random_memory(n=50, dim=16, seed=0, root=None) -> PrefMem:
    rng = np.random.default_rng(seed)
    keys = rng.normal(size=(n, dim)).astype(np.float32)
    keys /= np.linalg.norm(keys, axis=1, keepdims=True)
    snippets = {"observation.state": rng.normal(size=(n, 2, 2)).astype(np.float32),
                "action": rng.normal(size=(n, 8, 2)).astype(np.float32)}
    entries = [{"episode_index": i // 10, "frame_index": i, "preference": {"force_threshold": 5.0}} for i in range(n)]
    return PrefMem(keys, snippets, entries, {"encoder": "policy", "encoder_fingerprint": "x"}, root=root)


def window(memory, i):
    return {k: v[i] for k, v in memory.snippets.items()}


def test_delta_rule_overwrites_near_and_appends_far():
    memory = random_memory()
    new = Preference(force_threshold=2.0)
    # A key equal to entry 7's: similarity 1 >= delta -> overwrite entry 7 only.
    record = memory.update(memory.embeddings[7], new, delta=0.95, top_n=3, window=window(memory, 7))
    assert record["action"] == "overwrite" and record["indices"] == [7] and len(memory) == 50
    assert memory.preferences[7].force_threshold == 2.0 and memory.preferences[8].force_threshold == 5.0
    assert memory.entries[7]["preference"] == {"force_threshold": 2.0}
    # An orthogonal-ish key: below delta -> a new entry from the current window.
    far = -memory.embeddings.mean(0)
    far /= np.linalg.norm(far)
    record = memory.update(far, Preference(regions=(Region("circle", center=(1, 1), radius=1),)), delta=0.95,
                           window=window(memory, 0))
    assert record["action"] == "append" and len(memory) == 51 and memory.entries[-1]["source"] == "runtime"
    hit = memory.query(far, top_n=1)
    assert hit.indices[0, 0] == 50 and hit.scores[0, 0] == pytest.approx(1.0, abs=1e-5)
    assert memory.preferences[50].regions[0].kind == "circle"


def test_save_load_round_trip_and_corruption_is_detected(tmp_path):
    memory = random_memory(root=tmp_path)
    memory.update(memory.embeddings[3], Preference(force_threshold=1.5), delta=0.9)
    memory.save()
    loaded = PrefMem.load(tmp_path)
    assert len(loaded) == 50 and loaded.preferences[3].force_threshold == 1.5
    np.testing.assert_array_equal(loaded.embeddings, memory.embeddings)
    live = tmp_path / (tmp_path / "CURRENT").read_text()
    data = bytearray((live / "entries.json").read_bytes())
    data[5] ^= 0x20
    (live / "entries.json").write_bytes(bytes(data))
    with pytest.raises(PrefMemError, match="corrupt"):
        PrefMem.load(tmp_path)
    with pytest.raises(PrefMemError, match="not a PrefMem folder"):
        PrefMem.load(tmp_path / "nowhere")


def test_a_kill_during_a_write_leaves_the_old_or_the_new_state(tmp_path):
    base = random_memory(n=2000, dim=256, root=tmp_path)
    base.save()
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from test_memory import random_memory
        from lerobot_ragdiff.preferences import Preference
        from lerobot_ragdiff.memory.store import PrefMem
        memory = PrefMem.load({str(tmp_path)!r})
        i = 0
        while True:
            i += 1
            memory.preferences[0] = Preference(force_threshold=float(i))
            memory.entries[0]["preference"] = memory.preferences[0].to_dict()
            memory.save()
            print(i, flush=True)
    """)
    for delay in (0.3, 0.7, 1.1, 1.6):
        proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
        time.sleep(delay + 2.0)  # interpreter start-up, then writes in flight
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        loaded = PrefMem.load(tmp_path)  # never corrupt: checksum verified on load
        assert len(loaded) == 2000
        assert loaded.preferences[0].force_threshold is not None


def test_faiss_and_exact_agree_on_top_n():
    rng = np.random.default_rng(1)
    data = rng.normal(size=(5000, 32)).astype(np.float32)
    data /= np.linalg.norm(data, axis=1, keepdims=True)
    queries = data[rng.choice(5000, 100, replace=False)] + 0.05 * rng.normal(size=(100, 32)).astype(np.float32)
    queries /= np.linalg.norm(queries, axis=1, keepdims=True)
    exact, approx = ExactIndex(32), FaissIndex(32)
    exact.add(data)
    approx.add(data)
    (es, ei), (fs, fi) = exact.search(queries, 5), approx.search(queries, 5)
    recall = np.mean([len(set(a) & set(b)) / 5 for a, b in zip(ei, fi, strict=True)])
    assert recall >= 0.95
    assert (ei[:, 0] == fi[:, 0]).mean() >= 0.98
    same = ei[:, 0] == fi[:, 0]
    np.testing.assert_allclose(fs[same, 0], es[same, 0], rtol=1e-5, atol=1e-5)  # same entry, same similarity
    assert np.all(np.diff(es, axis=1) <= 1e-6)  # exact scores come sorted, best first


def test_mismatched_memories_and_queries_are_clear_errors():
    memory = random_memory()
    with pytest.raises(PrefMemError, match="dim"):
        memory.query(np.ones((1, 7), np.float32))
    with pytest.raises(PrefMemError, match="encoder"):
        memory.check_compatible("clip", "x", {})
    with pytest.raises(PrefMemError, match="per-step shape"):
        memory.check_compatible("policy", "x", {"observation.state": (5,)})
    with pytest.raises(PrefMemError, match="window"):
        memory.update(-memory.embeddings[0], Preference(force_threshold=1.0), delta=1.0)
    with pytest.raises(PrefMemError, match="rows"):
        PrefMem(memory.embeddings, {"action": memory.snippets["action"][:3]}, memory.entries, {})


# --- the policy with a memory -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def policy_and_memory(pusht_dataset, tmp_path_factory):
    from lerobot_ragdiff.configuration_ragdiff import GuidanceConfig
    from lerobot_ragdiff.memory.build import build_memory
    from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy

    repo_id, root = pusht_dataset
    ds, config = tiny_dataset_policy_config(
        repo_id, root, guidance=GuidanceConfig(value_scale=1.0, value_schedule="constant", guard_iters=20))
    policy = RagDiffPolicy(config, dataset_stats=ds.meta.stats).eval()
    out = tmp_path_factory.mktemp("mem") / "prefmem"
    memory = build_memory(policy, root, repo_id, out, stride=3)
    return policy, memory, ds


def obs(ds, i, b=1):
    return {k: torch.as_tensor(ds[i][k]).unsqueeze(0).repeat(b, *([1] * torch.as_tensor(ds[i][k]).ndim))
            for k in ("observation.state", "observation.environment_state")}


def test_memory_build_covers_the_dataset(policy_and_memory):
    _, memory, ds = policy_and_memory
    assert len(memory) == sum(len(range(0, 30, 3)) for _ in range(3))
    assert memory.snippets["action"].shape == (len(memory), 8, 2)
    assert (memory.root / "dataset" / "meta" / "info.json").is_file()
    manifest = json.loads((memory.root / (memory.root / "CURRENT").read_text() / "manifest.json").read_text())
    assert manifest["encoder"] == "policy" and manifest["count"] == len(memory) and manifest["checksum"]
    # A window of the dataset retrieves its own entry first.
    policy = policy_and_memory[0]
    policy.attach_memory(memory)
    entry = memory.entries[4]
    window = {k: torch.from_numpy(memory.snippets[k][4:5]) for k in ("observation.state", "observation.environment_state")}
    key = policy.retrieval.window_encoder.encode_windows(window)
    assert memory.query(key, 1).indices[0, 0] == 4 and entry["source"] == "demo"


@contextlib.contextmanager
def configured(policy, **overrides):
    """Set `policy.config` fields (dotted names) for one test and restore them after, since the
    policy fixture is shared by the module."""
    saved = []
    for name, value in overrides.items():
        *parents, leaf = name.split(".")
        target = policy.config
        for parent in parents:
            target = getattr(target, parent)
        saved.append((target, leaf, getattr(target, leaf)))
        setattr(target, leaf, value)
    try:
        yield policy
    finally:
        for target, leaf, value in reversed(saved):
            setattr(target, leaf, value)


def normalized(policy, raw: dict) -> dict:
    return {k: policy.stats.normalize(v, k) for k, v in raw.items()}


@pytest.mark.parametrize("mode", ["dp", "sr", "iatten", "value", "ragdiff", "ragdiff_guard"])
def test_every_mode_selects_actions(policy_and_memory, mode):
    policy, memory, ds = policy_and_memory
    policy.attach_memory(memory)
    region = {"regions": [{"kind": "circle", "center": [250, 250], "radius": 80}]}
    with configured(policy, sampler=mode, **{"guidance.preference": region}):
        policy.reset()
        for i in range(5):
            with torch.inference_mode():  # as lerobot-eval runs policies
                action = policy.select_action(normalized(policy, obs(ds, i, b=2)))
            assert action.shape == (2, 2) and torch.isfinite(action).all()


def test_guardrail_keeps_every_action_out_of_the_region(policy_and_memory):
    policy, memory, ds = policy_and_memory
    policy.attach_memory(memory)
    region = {"kind": "circle", "center": [float(x) for x in ds[10]["observation.state"]], "radius": 60}
    with configured(policy, sampler="ragdiff_guard", **{"guidance.preference": {"regions": [region]}}):
        policy.reset()
        chunk = policy.predict_action_chunk({k: v.unsqueeze(1).repeat(1, 2, 1)
                                             for k, v in normalized(policy, obs(ds, 10, b=3)).items()})
        actions = policy.stats.unnormalize(chunk, "action")
        dist = (actions - torch.tensor(region["center"])).norm(dim=-1)
        assert (dist >= 60).all(), dist.min()


class _FlatForce(torch.nn.Module):
    """A force model far above any limit and nearly flat in the action: where g_phi looks like this,
    a full Newton step to the limit is metres long."""

    def forward(self, state, action):
        return 50.0 + 1e-4 * action.sum(-1)


def test_guardrail_force_projection_is_bounded_per_step():
    config, policy = tiny_env_state_policy(2, 1.0, force_max=50.0)
    policy.eval()
    assert policy.forces.force_head is not None
    policy.forces.force_head = _FlatForce()
    chunk, n_past = torch.zeros(1, config.horizon, 4), config.n_obs_steps - 1
    moved = {}
    for bound in (0.01, 1e9):
        with configured(policy, **{"guidance.guard_max_step": bound, "guidance.guard_iters": 5}):
            out = policy.guidance.costs.guard_fn([Preference(force_threshold=5.0)], torch.zeros(1, 5))(chunk)
        moved[bound] = (out - chunk)[:, n_past:].norm(dim=-1)
    assert (moved[0.01] <= 5 * 0.01 + 1e-5).all() and (moved[0.01] > 0.04).all()
    assert (moved[1e9] > 1.0).all()  # unbounded, the same projection leaves the data entirely


def test_stated_preference_goes_through_the_delta_rule_and_is_recalled(policy_and_memory):
    policy, memory, ds = policy_and_memory
    policy.attach_memory(memory)
    with configured(policy, sampler="value", **{"memory.delta": 0.999}):
        policy.reset()
        o = normalized(policy, obs(ds, 20))
        policy.select_action(o)
        record = policy.update_preference({"force_threshold": 3.0})
        assert record["action"] in ("overwrite", "append")
        policy.reset()  # next episode: nothing stated, the memory recalls it
        policy.select_action(o)
        assert policy.last_retrieval["preferences"][0].force_threshold == 3.0


def test_strictest_rule_recalls_the_lowest_retrieved_force_limit(policy_and_memory):
    policy, memory, ds = policy_and_memory
    fresh = PrefMem.load(memory.root)
    policy.attach_memory(fresh)
    window = {k: v.unsqueeze(1).repeat(1, policy.config.n_obs_steps, 1) for k, v in normalized(policy, obs(ds, 20)).items()}
    with configured(policy, **{"memory.top_n": 3}):
        nearest = policy.retrieve(window)
        second = int(nearest["indices"][0, 1])  # not the nearest entry: the nearest rule ignores it
        fresh.preferences[second] = Preference(force_threshold=1.5)
        assert policy.retrieve(window)["preferences"][0] == fresh.preferences[int(nearest["indices"][0, 0])]
        with configured(policy, **{"memory.force_limit_from": "strictest"}):
            recalled = policy.retrieve(window)["preferences"][0]
        assert recalled.force_threshold == 1.5
        assert recalled.regions == fresh.preferences[int(nearest["indices"][0, 0])].regions  # the rest: nearest's
    policy.attach_memory(memory)
    with pytest.raises(ValueError, match="force_limit_from"):
        MemoryConfig(force_limit_from="lowest").validate()


def test_remembering_a_statement_leaves_the_episodes_sampling_noise_alone(policy_and_memory):
    # I-Atten at attn_scale 0 is DP: with the noise stream untouched by the memory write, an episode
    # with a statement samples exactly the actions of one without.
    policy, memory, ds = policy_and_memory
    o = normalized(policy, obs(ds, 20))
    actions = {}
    for stated in (False, True):
        fresh = PrefMem.load(memory.root)  # a copy: the write must not leak into other tests

        def written():
            return len(fresh), sum(bool(e.get("updated")) for e in fresh.entries)

        before = written()
        policy.attach_memory(fresh)
        with configured(policy, sampler="iatten", **{"guidance.attn_scale": 0.0}):
            policy.reset()
            torch.manual_seed(0)
            if stated:
                policy.retrieval.stated[0] = Preference(force_threshold=3.0)  # as read from observation.preference
            actions[stated] = torch.stack([policy.select_action(o) for _ in range(2 * policy.config.n_action_steps)])
            assert (written() != before) == stated
    torch.testing.assert_close(actions[True], actions[False], rtol=0, atol=0)
    policy.attach_memory(memory)


def test_policy_rejects_a_memory_of_another_policy(policy_and_memory):
    policy, memory, _ = policy_and_memory
    other = random_memory(dim=32)
    with pytest.raises(PrefMemError, match="fingerprint"):
        policy.attach_memory(other)


def test_index_is_chosen_by_size_and_grows_incrementally():
    rng = np.random.default_rng(2)
    small = random_memory(n=50)
    assert small.index_kind == "exact"
    keys = rng.normal(size=(300, 16)).astype(np.float32)
    keys /= np.linalg.norm(keys, axis=1, keepdims=True)
    big = PrefMem(keys, {"action": np.zeros((300, 8, 2), np.float32)},
                  [{"preference": {}} for _ in range(300)], {}, faiss_min_entries=200)
    assert big.index_kind == "faiss"
    new = -keys.mean(0)
    new /= np.linalg.norm(new)
    record = big.update(new, Preference(force_threshold=1.0), delta=0.99, window={"action": np.zeros((8, 2))})
    assert record["action"] == "append" and len(big) == 301
    assert big.query(new, top_n=1).indices[0, 0] == 300  # the appended entry is searchable at once


def test_inspect_separates_in_episode_from_other_episode_neighbours():
    from lerobot_ragdiff.scripts.memory import nearest_similarities, summary

    rng = np.random.default_rng(3)
    memory = random_memory(n=60, dim=16)
    centres = rng.normal(size=(6, 16))  # entries of one episode lie near its centre: a cluster
    keys = centres[np.arange(60) // 10] + 0.1 * rng.normal(size=(60, 16))
    memory.embeddings = (keys / np.linalg.norm(keys, axis=1, keepdims=True)).astype(np.float32)
    near = nearest_similarities(memory)
    assert len(near["in_episode"]) == len(near["other_episode"]) == 60
    assert near["in_episode"].min() > near["other_episode"].max()  # the gap where delta goes
    report = summary(memory)
    assert report["nearest_in_episode_similarity_quantiles"][0.05] > report["nearest_other_episode_similarity_quantiles"][0.95]
