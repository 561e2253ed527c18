"""PrefMem under concurrent writers, crafted and corrupt folders, and growth: the lock and the change
log, validation of everything stored or read, constant bytes per update, the cap and its eviction."""

import hashlib
import json
import multiprocessing
import os
import time
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from lerobot_ragdiff.memory import store
from lerobot_ragdiff.memory.checks import check_revision
from lerobot_ragdiff.memory.store import PrefMem, PrefMemError, content_digest
from lerobot_ragdiff.preferences import Preference


def unit_rows(rng, n, dim):
    keys = rng.normal(size=(n, dim)).astype(np.float32)
    return keys / np.linalg.norm(keys, axis=1, keepdims=True)


def make_memory(n=40, dim=16, seed=0, root=None, **kwargs) -> PrefMem:
    rng = np.random.default_rng(seed)
    snippets = {"observation.state": rng.normal(size=(n, 2, 2)).astype(np.float32),
                "action": rng.normal(size=(n, 4, 2)).astype(np.float32)}
    entries = [{"episode_index": i // 10, "frame_index": i, "preference": {"force_threshold": 5.0}, "source": "demo"}
               for i in range(n)]
    return PrefMem(unit_rows(rng, n, dim), snippets, entries, {"encoder": "policy", "encoder_fingerprint": "x"},
                   root=root, **kwargs)


def window(memory, i=0):
    return {k: v[i] for k, v in memory.snippets.items()}


def far_key(rng, dim):
    return unit_rows(rng, 1, dim)[0]


def live(root: Path) -> Path:
    return root / (root / "CURRENT").read_text()


def reseal(folder: Path) -> None:
    """Recompute a (crafted) index's checksum as the format defines it: sha256 over each index file's
    name and bytes, then over the manifest's other fields as sorted JSON."""
    manifest = json.loads((folder / "manifest.json").read_text())
    digest = hashlib.sha256()
    for name in ("embeddings.safetensors", "snippets.safetensors", "entries.json"):
        digest.update(name.encode())
        digest.update((folder / name).read_bytes())
    rest = {k: v for k, v in manifest.items() if k != "checksum"}
    digest.update(b"manifest.json")
    digest.update(json.dumps(rest, sort_keys=True).encode())
    manifest["checksum"] = digest.hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))


# --- 1. concurrent writers and readers ---------------------------------------------------------------
def writer(root: str, w: int, acks: str) -> None:
    rng = np.random.default_rng(100 + w)
    live = PrefMem.load(root)  # a policy with persist_updates: one long-lived memory, saved per update
    with open(acks, "w") as out:
        for k in range(15):
            # as `lerobot-ragdiff-memory update` does: load, overwrite entries, save
            cli = PrefMem.load(root)
            i = 10 * w + k % 10
            cli.preferences[i] = cli.preferences[i].merged_with(Preference(force_threshold=1.0 + w + k / 100))
            cli.preferences[39] = cli.preferences[39].merged_with(
                Preference(force_threshold=float(k + 1)) if w == 0 else Preference(instruction=f"from {w} {k}"))
            cli.save()
            print("ack-update", i, 1.0 + w + k / 100, file=out, flush=True)
            # the delta rule: a key far from every entry appends one
            live.update(far_key(rng, live.dim), Preference(force_threshold=100.0 * (w + 1) + k), delta=1.01,
                        window=window(live))
            live.save()
            print("ack-append", 100.0 * (w + 1) + k, file=out, flush=True)


def reader(root: str, stop: str, result: str) -> None:
    loads, failures = 0, []
    while not os.path.exists(stop):
        try:
            assert len(PrefMem.load(root)) >= 40
            loads += 1
        except Exception as err:  # noqa: BLE001  (any failure counts)
            failures.append(repr(err))
    Path(result).write_text(json.dumps({"loads": loads, "failures": failures}))


def test_two_writers_lose_no_acknowledged_update_and_readers_never_fail(tmp_path):
    root = tmp_path / "memory"
    make_memory(root=root).save()
    stop, result = tmp_path / "stop", tmp_path / "reader.json"
    fork = multiprocessing.get_context("fork")  # the test's imports are inherited: no interpreter start-up
    reading = fork.Process(target=reader, args=(str(root), str(stop), str(result)), daemon=True)
    writers = [fork.Process(target=writer, args=(str(root), w, str(tmp_path / f"acks{w}")), daemon=True)
               for w in (0, 1)]
    try:
        for process in (reading, *writers):
            process.start()
        for process in writers:
            process.join(timeout=300)
    finally:
        stop.touch()
        reading.join(timeout=60)
        for process in (reading, *writers):
            if process.is_alive():
                process.kill()
    assert [process.exitcode for process in writers] == [0, 0]
    acks = [line.split() for w in (0, 1) for line in (tmp_path / f"acks{w}").read_text().splitlines()]
    assert len(acks) == 60

    memory = PrefMem.load(root)
    assert len(memory) == 40 + 30
    appended = sorted(p.force_threshold for p in memory.preferences[40:])
    assert appended == sorted(float(a[1]) for a in acks if a[0] == "ack-append")
    last = {}
    for a in acks:
        if a[0] == "ack-update":
            last[int(a[1])] = float(a[2])
    for i, force in last.items():  # each writer's last write to its entries is there
        assert memory.preferences[i].force_threshold == pytest.approx(force)
    # both writers changed entry 39 (different fields): both changes survive
    assert memory.preferences[39].force_threshold == 15.0 and memory.preferences[39].instruction == "from 1 14"
    read = json.loads(result.read_text())
    assert read["failures"] == [] and read["loads"] > 0
    assert not list(root.glob(".*.tmp")) and not list(root.glob(".index-*.partial"))
    assert len(list(root.glob("index-*"))) <= 2


def test_a_stale_writer_merges_into_the_latest_state(tmp_path):
    make_memory(root=tmp_path).save()
    a, b = PrefMem.load(tmp_path), PrefMem.load(tmp_path)
    rng = np.random.default_rng(1)
    a.update(a.embeddings[3], Preference(force_threshold=1.5), delta=0.99)
    a.update(far_key(rng, a.dim), Preference(force_threshold=7.0), delta=1.01, window=window(a))
    a.save()
    b.update(b.embeddings[3], Preference(instruction="slowly"), delta=0.99)
    b.update(far_key(rng, b.dim), Preference(force_threshold=8.0), delta=1.01, window=window(b))
    b.save()
    assert len(b) == 42  # b's view now holds a's change too
    loaded = PrefMem.load(tmp_path)
    assert loaded.preferences[3] == Preference(force_threshold=1.5, instruction="slowly")
    assert [p.force_threshold for p in loaded.preferences[40:]] == [7.0, 8.0]
    np.testing.assert_array_equal(loaded.embeddings, b.embeddings)
    assert loaded.query(b.embeddings[41]).indices[0, 0] == 41


def test_leftovers_of_killed_writers_go_with_the_next_write(tmp_path):
    memory = make_memory(root=tmp_path)
    memory.save()
    folder = live(tmp_path)
    (tmp_path / ".CURRENT.deadbeef.tmp").write_text("index-x")
    (tmp_path / ".index-0123456789ab.partial").mkdir()
    (folder / "changes").mkdir()
    (folder / "changes" / ".00000001.deadbeef.tmp").write_bytes(b"half")
    memory.update(memory.embeddings[0], Preference(force_threshold=2.0), delta=0.99)
    memory.save()
    assert not list(tmp_path.glob(".CURRENT.*.tmp")) and not list(tmp_path.glob(".index-*.partial"))
    assert not list((folder / "changes").glob(".*"))
    assert PrefMem.load(tmp_path).preferences[0].force_threshold == 2.0


def test_cleanup_keeps_the_live_and_the_previous_index_only(tmp_path):
    memory = make_memory(root=tmp_path)
    folders = [memory.save(compact=True).name for _ in range(4)]
    assert sorted(p.name for p in tmp_path.glob("index-*")) == sorted(folders[-2:])
    assert live(tmp_path).name == folders[-1]


# --- 2. nothing non-finite or malformed is stored or trusted ------------------------------------------
def test_every_way_in_rejects_non_finite_and_non_unit_values(tmp_path):
    memory = make_memory()
    rng = np.random.default_rng(2)
    with pytest.raises(PrefMemError, match="norm"):
        memory.update(far_key(rng, memory.dim) * 1e6, Preference(force_threshold=1.0), delta=0.9, window=window(memory))
    nan_key = far_key(rng, memory.dim)
    nan_key[0] = np.nan
    with pytest.raises(PrefMemError, match="not finite"):
        memory.update(nan_key, Preference(force_threshold=1.0), delta=0.9, window=window(memory))
    bad_window = window(memory)
    bad_window["action"] = bad_window["action"].copy()
    bad_window["action"][1, 0] = np.inf
    with pytest.raises(PrefMemError, match="Entry 40: its `action` snippet is not finite"):
        memory.update(far_key(rng, memory.dim), Preference(force_threshold=1.0), delta=1.01, window=bad_window)
    assert len(memory) == 40  # nothing half-appended
    keys = unit_rows(rng, 5, 8)
    keys[2] *= 1e6
    with pytest.raises(PrefMemError, match="Entry 2: its key has norm"):
        PrefMem(keys, {"action": np.zeros((5, 4, 2), np.float32)}, [{"preference": {}}] * 5, {})
    with pytest.raises(PrefMemError, match="Entry 1: its preference holds a non-finite"):
        PrefMem(unit_rows(rng, 2, 8), {"action": np.zeros((2, 4, 2), np.float32)},
                [{"preference": {}}, {"preference": {"force_threshold": float("nan")}}], {})
    saved = make_memory(root=tmp_path)
    saved.embeddings[5] *= 3.0  # mutated in place after construction: save re-checks
    with pytest.raises(PrefMemError, match="Entry 5"):
        saved.save()


@pytest.mark.parametrize("craft", ["scaled_key", "nan_snippet", "nan_preference"])
def test_a_crafted_memory_is_rejected_on_load_naming_the_entry(tmp_path, craft):
    make_memory(root=tmp_path).save()
    folder = live(tmp_path)
    if craft == "scaled_key":
        tensors = load_file(folder / "embeddings.safetensors")
        tensors["embeddings"][7] *= 1e6
        save_file(tensors, folder / "embeddings.safetensors")
        expected = "Entry 7: its key has norm"
    elif craft == "nan_snippet":
        snippets = load_file(folder / "snippets.safetensors")
        snippets["action"][12, 0, 1] = np.nan
        save_file(snippets, folder / "snippets.safetensors")
        expected = "Entry 12: its `action` snippet is not finite"
    else:
        entries = json.loads((folder / "entries.json").read_text())
        entries[3]["preference"]["force_threshold"] = float("inf")
        (folder / "entries.json").write_text(json.dumps(entries))
        expected = "Entry 3: its preference holds a non-finite"
    reseal(folder)
    with pytest.raises(PrefMemError, match=expected):
        PrefMem.load(tmp_path)


@pytest.mark.parametrize("name", ["../other/index-abc", "/tmp", "index-abc/../../x", "", "index-a b", "index-link"])
def test_current_must_name_an_index_folder_inside_the_memory(tmp_path, name):
    outside = tmp_path / "other"
    make_memory(root=outside).save()
    root = tmp_path / "memory"
    make_memory(root=root).save()
    (root / "index-link").symlink_to(live(outside), target_is_directory=True)
    (root / "CURRENT").write_text(name)
    with pytest.raises(PrefMemError, match="CURRENT names"):
        PrefMem.load(root)


def test_hub_revisions_and_missing_paths_are_clear_errors(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    for revision in ("../../..", "main/../..", "/etc", "..\\x", ""):
        with pytest.raises(PrefMemError, match="[Rr]evision"):
            PrefMem.from_pretrained("user/memory", revision=revision)
    assert check_revision("refs/pr/1") == "refs/pr/1" and check_revision("v1.0") == "v1.0"
    for source in (str(tmp_path / "missing"), "user/not_in_the_cache"):
        with pytest.raises(PrefMemError, match="no such local folder"):
            PrefMem.from_pretrained(source)


@pytest.mark.parametrize("target", ["manifest", "embeddings", "dataset", "change_record"])
def test_the_checksum_covers_everything_that_is_read(tmp_path, target):
    (tmp_path / "dataset" / "data").mkdir(parents=True)
    (tmp_path / "dataset" / "data" / "episode_0.parquet").write_bytes(b"frames" * 100)
    memory = make_memory(root=tmp_path)
    memory.save()
    memory.update(memory.embeddings[0], Preference(force_threshold=2.0), delta=0.99)
    memory.save()
    folder = live(tmp_path)
    path = {"manifest": folder / "manifest.json", "embeddings": folder / "embeddings.safetensors",
            "dataset": tmp_path / "dataset" / "data" / "episode_0.parquet",
            "change_record": next((folder / "changes").iterdir())}[target]
    if target == "manifest":
        manifest = json.loads(path.read_text())
        manifest["encoder_fingerprint"] = "another"
        path.write_text(json.dumps(manifest))
    else:
        data = bytearray(path.read_bytes())
        data[-3] ^= 0x01
        path.write_bytes(bytes(data))
    with pytest.raises(PrefMemError, match="corrupt"):
        PrefMem.load(tmp_path)


def test_memories_of_the_first_checksum_scheme_still_load():
    shipped = Path(store.__file__).parents[1] / "demo_assets" / "prefmem"
    manifest = json.loads((live(shipped) / "manifest.json").read_text())
    assert "checksum_scheme" not in manifest
    memory = PrefMem.load(shipped)
    assert len(memory) == manifest["count"] and memory.manifest["checksum"] == manifest["checksum"]


# --- 3. persistence cost and the cap -----------------------------------------------------------------
def written_bytes(root: Path, before: dict) -> int:
    after = {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*") if p.is_file() and p.name != ".lock"}
    return sum(size for p, (size, mtime) in after.items() if before.get(p) != (size, mtime))


def snapshot(root: Path) -> dict:
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*") if p.is_file()}


def test_persistence_cost_per_update_does_not_grow_with_the_memory(tmp_path):
    """Bytes written per persisted overwrite / append, and the time of a save, at 1k and 20k entries."""
    cost, seconds = {}, {}
    for n in (1_000, 20_000):
        root = tmp_path / str(n)
        # the exact index at both sizes: what is measured is persistence, not FAISS's graph build
        make_memory(n=n, dim=128, root=root, index_kind="exact").save()
        memory = PrefMem.load(root, index_kind="exact")
        rng = np.random.default_rng(n)
        cost[n], times = [], []
        for k in range(12):
            before = snapshot(root)
            memory.update(memory.embeddings[k], Preference(force_threshold=1.0 + k), delta=0.99)
            start = time.perf_counter()
            memory.save()
            times.append(time.perf_counter() - start)
            overwrite = written_bytes(root, before)
            before = snapshot(root)
            memory.update(far_key(rng, memory.dim), Preference(force_threshold=9.0), delta=1.01, window=window(memory))
            memory.save()
            cost[n].append((overwrite, written_bytes(root, before)))
        seconds[n] = float(np.median(times))
        loaded = PrefMem.load(root, index_kind="exact")
        assert len(loaded) == n + 12 and loaded.preferences[11].force_threshold == 12.0
    for (small_set, small_append), (big_set, big_append) in zip(cost[1_000], cost[20_000], strict=True):
        assert big_set <= small_set + 64 and big_append <= small_append + 64
        assert big_append < 4_000  # one row (key + snippets + entry), not the index
    assert seconds[20_000] <= 2.0 * seconds[1_000] + 0.005, seconds


def test_the_log_is_folded_into_a_new_index(tmp_path, monkeypatch):
    monkeypatch.setattr(store, "MAX_CHANGE_RECORDS", 3)
    memory = make_memory(root=tmp_path)
    first = memory.save().name
    digests = {content_digest(tmp_path)}
    for k in range(3):
        memory.update(memory.embeddings[k], Preference(force_threshold=1.0 + k), delta=0.99)
        folder = memory.save()
        digests.add(content_digest(tmp_path))
    assert folder.name != first and not (folder / "changes").exists()  # folded at the third record
    assert len(digests) == 4  # every published write changes the digest
    loaded = PrefMem.load(tmp_path)
    assert [p.force_threshold for p in loaded.preferences[:4]] == [1.0, 2.0, 3.0, 5.0]


def test_the_cap_evicts_the_oldest_runtime_entries_only(tmp_path):
    memory = make_memory(n=40, root=tmp_path, max_entries=43)
    memory.save()
    memory = PrefMem.load(tmp_path, max_entries=43)
    rng = np.random.default_rng(4)
    for k in range(5):
        memory.update(far_key(rng, memory.dim), Preference(force_threshold=10.0 + k), delta=1.01, window=window(memory))
        if k == 2:
            memory.save()
    memory.save()
    assert len(memory) == 43
    for view in (memory, PrefMem.load(tmp_path, max_entries=43)):
        assert [p.force_threshold for p in view.preferences[40:]] == [12.0, 13.0, 14.0]
        assert all(e["source"] == "demo" for e in view.entries[:40])
    small = make_memory(n=40, max_entries=10)  # dataset entries are never evicted, the newest entry neither
    for force in (1.0, 2.0):
        small.update(far_key(rng, small.dim), Preference(force_threshold=force), delta=1.01, window=window(small))
        assert len(small) == 41 and small.preferences[-1].force_threshold == force
    assert all(e["source"] == "demo" for e in small.entries[:40])
    with pytest.raises(PrefMemError, match="max_entries"):
        make_memory(max_entries=0)


def test_the_memory_error_is_a_value_error():
    # The CLIs catch ValueError (and PrefMemError by name) to print one line.
    assert issubclass(PrefMemError, ValueError)
