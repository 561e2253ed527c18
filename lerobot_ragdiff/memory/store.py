"""PrefMem: the preference memory (paper §IV-C).

An entry is (key q_i, reference to a frame of a LeRobotDataset, observation window, action snippet,
preference p_i). On disk a memory is one folder, pushable as a Hub dataset repo:

    dataset/                the LeRobotDataset the demo entries come from (LeRobot's own format)
    index-<version>/        embeddings.safetensors  keys (N, D) [+ text keys (N, Dt)]
                            snippets.safetensors    windows and action snippets, physical units
                            entries.json            per entry: episode/frame, preference, instruction
                            manifest.json           encoder, dims, dataset revision, counts, checksum
                            changes/NNNNNNNN-<sha256>.safetensors
                                                    the change log: updates, appends and evictions
                                                    since the index was written, applied in order
    CURRENT                 the name of the live index folder
    .lock                   the writers' lock (memory/lock.py)

Persistence. A full write builds a new `index-<version>/` and then atomically replaces `CURRENT`
(temp file + rename). Saving a memory to the folder it was loaded from writes only what changed, as
one change record (temp file + fsync + rename into `changes/`), so its cost does not grow with the
memory; the log is folded into a new index once its bytes reach the index's (or it holds
MAX_CHANGE_RECORDS records), which keeps the amortised cost per change constant too. A crash
mid-write leaves the old or the new state.

Concurrency. Every write holds the memory's lock and first re-reads the latest published state: if
another writer published since this memory was loaded, this memory's changes are replayed onto that
state (overwritten preferences merged field by field, appended entries appended), so no saved change
is lost. Clean-up runs under the lock and keeps the live and the previous index, so it never removes a
folder a writer is about to publish; leftovers of killed writers (temp files, partial folders) are
removed by the next write. Readers take no lock and retry with the new `CURRENT` if a writer removed
the folder they were reading.

Trust. Load verifies the checksum (over the index files, the manifest and, when it records one, the
copied dataset), every change record's digest, that `CURRENT` names a folder of this memory, and that
keys are finite and unit-norm, snippets and preferences finite; so does every path in (construction,
`update`, `save`). Failures are `PrefMemError`, naming the entry.

Capacity. `max_entries` (optional) caps the memory: appending beyond it evicts the oldest entries the
δ rule appended at runtime, first in first out. Entries built from the dataset are never evicted, nor
is the entry just appended, so a memory whose dataset entries alone reach the cap keeps them all plus
the newest runtime entry.
"""

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load as safetensors_load
from safetensors.numpy import save

from ..preferences import Preference
from .checks import (check_finite, check_index_name, check_keys, check_preference_values, check_revision)
from .errors import PrefMemError
from .index import make_index
from .lock import write_lock

__all__ = ["PrefMem", "PrefMemError", "QueryResult", "content_digest"]

FORMAT_VERSION = 1
# 1: sha256 over the three index files. 2: also over the manifest's other fields (and so over the
# dataset digest it records). Memories written with 1 still load when their checksum verifies.
CHECKSUM_SCHEME = 2
SNIPPET_ACTION = "action"
INDEX_FILES = ("embeddings.safetensors", "snippets.safetensors", "entries.json")
CHANGES = "changes"
MAX_CHANGE_RECORDS = 1024
LOAD_ATTEMPTS = 8
RUNTIME = "runtime"


@dataclass
class QueryResult:
    scores: np.ndarray  # (B, N) cosine similarities, best first
    indices: np.ndarray  # (B, N) entry indices

    @property
    def top_score(self) -> np.ndarray:
        return self.scores[:, 0]


# --- files ----------------------------------------------------------------------------------------
def _index_checksum(blobs: dict[str, bytes], manifest: dict, scheme: int) -> str:
    digest = hashlib.sha256()
    for name in INDEX_FILES:
        digest.update(name.encode())
        digest.update(blobs[name])
    if scheme >= 2:
        rest = {k: v for k, v in manifest.items() if k != "checksum"}
        digest.update(b"manifest.json")
        digest.update(json.dumps(rest, sort_keys=True).encode())
    return digest.hexdigest()


def _dataset_checksum(root: Path) -> str | None:
    """sha256 over the copied dataset's files (names and bytes), the hidden ones excepted (they are
    not pushed to the Hub)."""
    folder = root / "dataset"
    if not folder.is_dir():
        return None
    digest = hashlib.sha256()
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder)
        if any(part.startswith(".") for part in rel.parts) or not path.is_file():
            continue
        digest.update(rel.as_posix().encode())
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _current_name(root: Path) -> str | None:
    current = root / "CURRENT"
    if not current.is_file():
        return None
    return check_index_name(current.read_text().strip())


def _record_name(seq: int, digest: str) -> str:
    return f"{seq:08d}-{digest}.safetensors"


def _list_records(folder: Path) -> list[tuple[int, str, Path]]:
    """The change records of an index, in order; a gap in their numbers is a corrupt log."""
    if not folder.is_dir():
        raise FileNotFoundError(folder)
    changes = folder / CHANGES
    records = []
    if changes.is_dir():
        for path in changes.iterdir():
            seq, _, rest = path.name.partition("-")
            if seq.isdigit() and rest.endswith(".safetensors") and not path.name.startswith("."):
                records.append((int(seq), rest.removesuffix(".safetensors"), path))
    records.sort()
    for expected, (seq, _, path) in enumerate(records, 1):
        if seq != expected:
            raise PrefMemError(f"Memory index {folder} is corrupt: change record {expected} is missing")
    return records


def _read_record(path: Path, digest: str) -> tuple[list, dict[str, np.ndarray], int]:
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != digest:
        raise PrefMemError(f"Change record {path} is corrupt: checksum mismatch")
    try:
        (header_len,) = np.frombuffer(data[:8], dtype="<u8")
        header = json.loads(data[8:8 + int(header_len)])
        ops = json.loads(header.get("__metadata__", {})["ops"])
        tensors = safetensors_load(data)
    except Exception as err:  # noqa: BLE001  (any unreadable record is a corrupt log)
        raise PrefMemError(f"Change record {path} cannot be read: {err}") from err
    if not isinstance(ops, list):
        raise PrefMemError(f"Change record {path} is malformed: its ops are not a list")
    return ops, tensors, len(data)


def _write_record(folder: Path, seq: int, ops: list, tensors: dict[str, np.ndarray]) -> int:
    data = save({k: np.ascontiguousarray(v) for k, v in tensors.items()}, metadata={"ops": json.dumps(ops)})
    changes = folder / CHANGES
    changes.mkdir(exist_ok=True)
    tmp = changes / f".{seq:08d}.{uuid.uuid4().hex}.tmp"
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, changes / _record_name(seq, hashlib.sha256(data).hexdigest()))
    _fsync_dir(changes)
    return len(data)


def _remove_tree(path: Path) -> None:
    """Rename first (atomic: a reader sees the folder or nothing), then delete."""
    trash = path.with_name(f".trash-{uuid.uuid4().hex}")
    try:
        os.replace(path, trash)
    except OSError:
        return
    shutil.rmtree(trash, ignore_errors=True)


def _remove_leftovers(root: Path, current: str | None) -> None:
    """Temp files and partial folders of writers killed mid-write (the caller holds the lock)."""
    for tmp in root.glob(".CURRENT.*.tmp"):
        tmp.unlink(missing_ok=True)
    for partial in [*root.glob(".index-*.partial"), *root.glob(".trash-*")]:
        shutil.rmtree(partial, ignore_errors=True)
    if current is not None:
        for tmp in (root / current / CHANGES).glob(".*.tmp"):
            tmp.unlink(missing_ok=True)


def content_digest(root: str | Path) -> str | None:
    """A digest of a memory's live content (its index's checksum and its change records), or None
    without a memory: what changes whenever a write is published."""
    root = Path(root)
    try:
        name = _current_name(root)
        if name is None:
            return None
        checksum = str(json.loads((root / name / "manifest.json").read_text())["checksum"])
        records = _list_records(root / name)
    except (OSError, ValueError, KeyError):
        return None
    if not records:
        return checksum
    return hashlib.sha256(" ".join([checksum, *(d for _, d, _ in records)]).encode()).hexdigest()


# --- the change log --------------------------------------------------------------------------------
def _entry_id(entry) -> str | None:
    value = entry.get("id") if isinstance(entry, dict) else None
    return value if isinstance(value, str) else None


def _replay(embeddings, text_embeddings, snippets: dict, entries: list, records: list):
    """The state after the change records [(name, ops, tensors)]: one concatenation, whatever their
    number. Entries are addressed by their `id` (runtime entries) or position (the others, which
    precede every runtime entry with an id and are never evicted, so their positions never move)."""
    entries, alive = list(entries), [True] * len(entries)
    ids = {i: n for n, e in enumerate(entries) if (i := _entry_id(e)) is not None}
    chunks = {"embeddings": [embeddings], "text_embeddings": [text_embeddings],
              **{f"snippet/{k}": [v] for k, v in snippets.items()}}
    for name, ops, tensors in records:
        appended = 0
        for op in ops:
            kind = op.get("op") if isinstance(op, dict) else None
            if kind == "append":
                entry = op.get("entry")
                if not isinstance(entry, dict):
                    raise PrefMemError(f"Change record {name}: an appended entry is not an object")
                entries.append(entry)
                alive.append(True)
                if (i := _entry_id(entry)) is not None:
                    ids[i] = len(entries) - 1
                appended += 1
            elif kind in ("set", "evict"):
                ref = op.get("ref")
                if isinstance(ref, str):
                    pos = ids.get(ref)
                elif isinstance(ref, int) and not isinstance(ref, bool) and 0 <= ref < len(entries) \
                        and kind == "set" and _entry_id(entries[ref]) is None:
                    pos = ref
                else:
                    pos = None
                if pos is None or not alive[pos]:
                    raise PrefMemError(f"Change record {name}: it changes entry {ref!r}, which does not exist")
                if kind == "set":
                    if not isinstance(op.get("entry"), dict):
                        raise PrefMemError(f"Change record {name}: the entry set at {ref!r} is not an object")
                    entries[pos] = op["entry"]
                else:
                    alive[pos] = False
                    del ids[ref]
            else:
                raise PrefMemError(f"Change record {name}: unknown change {kind!r}")
        for key, parts in chunks.items():
            if parts[0] is None:
                continue
            rows = tensors.get(key, np.zeros((0,) + parts[0].shape[1:], parts[0].dtype)) if appended else None
            if appended and (rows.shape[0] != appended or rows.shape[1:] != parts[0].shape[1:]):
                raise PrefMemError(f"Change record {name}: `{key}` has shape {rows.shape}, expected "
                                   f"({appended}, {', '.join(map(str, parts[0].shape[1:]))})")
            if appended:
                parts.append(rows.astype(parts[0].dtype, copy=False))
    keep = np.asarray(alive, dtype=bool)
    out = {key: (None if parts[0] is None else np.concatenate(parts)[keep]) for key, parts in chunks.items()}
    kept = [e for e, a in zip(entries, alive, strict=True) if a]
    return (out["embeddings"], out["text_embeddings"],
            {k: out[f"snippet/{k}"] for k in snippets}, kept)


def _merge_preference(old: Preference, new: Preference, latest: Preference) -> Preference:
    """Three-way merge: the fields this writer changed (old -> new) applied to the latest state."""
    old_d, new_d, out = old.to_dict(), new.to_dict(), latest.to_dict()
    for key in set(old_d) | set(new_d):
        if old_d.get(key) != new_d.get(key):
            if key in new_d:
                out[key] = new_d[key]
            else:
                out.pop(key, None)
    return Preference.from_dict(out)


class PrefMem:
    """In-memory view of a preference memory, with query, the δ update rule and persistence."""

    def __init__(self, embeddings: np.ndarray, snippets: dict[str, np.ndarray], entries: list[dict],
                 manifest: dict, text_embeddings: np.ndarray | None = None, root: Path | None = None,
                 index_kind: str = "auto", faiss_min_entries: int = 20_000, max_entries: int | None = None):
        embeddings = np.asarray(embeddings)
        if embeddings.ndim != 2:
            raise PrefMemError(f"Keys must be an (entries, dim) array, got shape {embeddings.shape}")
        n = embeddings.shape[0]
        for key, value in snippets.items():
            if value.shape[0] != n:
                raise PrefMemError(f"Snippet `{key}` has {value.shape[0]} rows but the memory has {n} entries")
        if len(entries) != n:
            raise PrefMemError(f"{len(entries)} annotations for {n} entries")
        if text_embeddings is not None and (np.ndim(text_embeddings) != 2 or len(text_embeddings) != n):
            raise PrefMemError(f"Text keys have shape {np.shape(text_embeddings)}, expected ({n}, dim)")
        if max_entries is not None and (isinstance(max_entries, bool) or not isinstance(max_entries, int)
                                        or max_entries < 1):
            raise PrefMemError(f"max_entries must be a positive integer or None, got {max_entries!r}")
        check_keys(embeddings)
        if text_embeddings is not None:
            check_keys(text_embeddings, "text key", allow_zero=True)
        check_finite(snippets)
        self.embeddings = np.ascontiguousarray(embeddings, dtype=np.float32)
        self.text_embeddings = text_embeddings
        self.snippets = snippets
        self.entries = entries
        parsed = {}  # entries often share a preference: parse (and check) each distinct one once
        self.preferences = [self._parse_preference(e, i, parsed) for i, e in enumerate(entries)]
        self.manifest = manifest
        self.root = Path(root) if root is not None else None
        self.max_entries = max_entries
        self._index_kind, self._faiss_min = index_kind, faiss_min_entries
        self._index = make_index(index_kind, self.dim, n, faiss_min_entries)
        if n:
            self._index.add(self.embeddings)
        self._text_index = None
        self._positions = None  # runtime entry id -> position, built on first use
        self._mark_synced(None, None, 0)

    @staticmethod
    def _parse_preference(entry, i: int, parsed: dict) -> Preference:
        if not isinstance(entry, dict):
            raise PrefMemError(f"Entry {i}: its annotation is not an object")
        value = entry.get("preference") or {}
        try:
            text = json.dumps(value, sort_keys=True)
        except (TypeError, ValueError) as err:
            raise PrefMemError(f"Entry {i}: its preference is invalid: {err}") from err
        if text not in parsed:
            check_preference_values(value, i)
            try:
                parsed[text] = Preference.from_dict(value)
            except (TypeError, ValueError, KeyError, AttributeError) as err:
                raise PrefMemError(f"Entry {i}: its preference is invalid: {err}") from err
        return parsed[text]

    # --- basic facts -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.embeddings.shape[0]

    @property
    def dim(self) -> int:
        return self.embeddings.shape[1]

    @property
    def index_kind(self) -> str:
        return self._index.kind

    def check_compatible(self, encoder_name: str, fingerprint: str, snippet_shapes: dict[str, tuple]) -> None:
        """Raise a clear error if this memory was built for another encoder or other dimensions."""
        m = self.manifest
        if m.get("encoder") != encoder_name or m.get("encoder_fingerprint") != fingerprint:
            raise PrefMemError(
                f"Memory was built with encoder {m.get('encoder')!r} (fingerprint {m.get('encoder_fingerprint')}), "
                f"but the policy queries it with {encoder_name!r} (fingerprint {fingerprint}); rebuild it with "
                "`lerobot-ragdiff-memory build` for this policy."
            )
        for key, shape in snippet_shapes.items():
            have = self.snippets.get(key)
            if have is not None and tuple(have.shape[2:]) != tuple(shape):
                raise PrefMemError(f"Memory snippets `{key}` have per-step shape {tuple(have.shape[2:])}, "
                                   f"the policy expects {tuple(shape)}")

    # --- retrieval ---------------------------------------------------------------------------------
    def query(self, keys: np.ndarray, top_n: int = 1) -> QueryResult:
        keys = np.atleast_2d(np.asarray(keys, dtype=np.float32))
        if keys.shape[1] != self.dim:
            raise PrefMemError(f"Query keys have dim {keys.shape[1]}, the memory's keys have dim {self.dim}")
        if len(self) == 0:
            raise PrefMemError("The memory is empty")
        scores, idx = self._index.search(keys, top_n)
        return QueryResult(np.asarray(scores), np.asarray(idx))

    def query_text(self, text_keys: np.ndarray, top_n: int = 1) -> QueryResult:
        """Language retrieval: against text keys of the entries' instructions, or, for image-text
        encoders (CLIP/SigLIP), against the image keys themselves."""
        text_keys = np.atleast_2d(np.asarray(text_keys, dtype=np.float32))
        if self.text_embeddings is not None and self.text_embeddings.shape[1] == text_keys.shape[1]:
            if self._text_index is None:
                self._text_index = make_index("exact", self.text_embeddings.shape[1], len(self), self._faiss_min)
                self._text_index.add(self.text_embeddings)
            scores, idx = self._text_index.search(text_keys, top_n)
            return QueryResult(np.asarray(scores), np.asarray(idx))
        if text_keys.shape[1] == self.dim:
            return self.query(text_keys, top_n)
        raise PrefMemError("This memory has no text keys of that dimension: build it with a text encoder.")

    def snippet(self, indices: np.ndarray) -> dict[str, torch.Tensor]:
        """Windows and action snippets of entries (any index shape), as tensors in physical units."""
        return {k: torch.from_numpy(np.ascontiguousarray(v[indices])) for k, v in self.snippets.items()}

    # --- the δ update rule ---------------------------------------------------------------------------
    def update(self, key: np.ndarray, preference: Preference, delta: float, top_n: int = 1,
               window: dict[str, np.ndarray] | None = None, text_key: np.ndarray | None = None,
               instruction: str | None = None) -> dict:
        """Incorporate a stated preference (paper §IV-C d).

        If the nearest entries' similarity is >= delta, their stored preference is overwritten (those
        among the top_n whose similarity passes); otherwise a new entry is appended from the current
        window (`window`: its observation window and action snippet, physical units). Appending beyond
        `max_entries` evicts the oldest runtime entries (see the module docstring).
        Returns {"action": "overwrite"|"append", "indices": [...], "similarity": best}.
        """
        if not isinstance(preference, Preference):
            raise TypeError(f"preference must be a Preference, got {type(preference).__name__}")
        check_preference_values(preference.to_dict(), len(self))
        key = np.asarray(key, dtype=np.float32).reshape(1, -1)
        if key.shape[1] != self.dim:
            raise PrefMemError(f"The key has dim {key.shape[1]}, the memory's keys have dim {self.dim}")
        check_keys(key, first=len(self))
        best = -1.0
        if len(self):
            result = self.query(key, top_n)
            best = float(result.scores[0, 0])
            hits = [int(i) for s, i in zip(result.scores[0], result.indices[0], strict=True) if s >= delta]
            if hits:
                for i in hits:
                    self.preferences[i] = self.preferences[i].merged_with(preference)
                    self.entries[i]["preference"] = self.preferences[i].to_dict()
                    self.entries[i]["updated"] = True
                    self._touched.add(self._ref(i))
                return {"action": "overwrite", "indices": hits, "similarity": best}
        if window is None:
            raise PrefMemError("Appending a new entry needs the current observation window and action snippet")
        missing = set(self.snippets) - set(window)
        if missing:
            raise PrefMemError(f"The new entry's window lacks {sorted(missing)}")
        rows = {}
        for k in self.snippets:
            value = np.asarray(window[k], dtype=self.snippets[k].dtype)[None]
            if value.shape[1:] != self.snippets[k].shape[1:]:
                raise PrefMemError(f"New window `{k}` has shape {value.shape[1:]}, memory has {self.snippets[k].shape[1:]}")
            rows[k] = value
        check_finite({k: np.asarray(window[k])[None] for k in self.snippets}, first=len(self))
        text_row = None
        if self.text_embeddings is not None:
            text_row = (np.zeros((1, self.text_embeddings.shape[1]), np.float32) if text_key is None
                        else np.asarray(text_key, np.float32).reshape(1, -1))
            if text_row.shape[1] != self.text_embeddings.shape[1]:
                raise PrefMemError(f"The text key has dim {text_row.shape[1]}, the memory's have "
                                   f"{self.text_embeddings.shape[1]}")
            check_keys(text_row, "text key", first=len(self), allow_zero=True)
        entry = {"episode_index": -1, "frame_index": -1, "preference": preference.to_dict(),
                 "instruction": instruction, "source": RUNTIME, "id": uuid.uuid4().hex}
        self._append_rows(key, rows, text_row, [entry], [preference])
        self._appended.append(entry["id"])
        record = {"action": "append", "indices": [len(self) - 1], "similarity": best}
        evicted = self._apply_cap()
        if evicted:
            record["indices"] = [len(self) - 1]
            record["evicted"] = evicted
        return record

    # --- state changes (no validation: the callers validate) -----------------------------------------
    def _ref(self, i: int):
        return _entry_id(self.entries[i]) or i

    def _position(self, ref) -> int | None:
        if isinstance(ref, str):
            if self._positions is None:
                self._positions = {i: n for n, e in enumerate(self.entries) if (i := _entry_id(e)) is not None}
            return self._positions.get(ref)
        return ref if 0 <= ref < len(self) and _entry_id(self.entries[ref]) is None else None

    def _append_rows(self, keys, rows: dict, text_rows, entries: list[dict], preferences: list[Preference]):
        for k in self.snippets:
            self.snippets[k] = np.concatenate([self.snippets[k], rows[k]])
        self.embeddings = np.concatenate([self.embeddings, keys])
        self._index.add(keys)
        if self.text_embeddings is not None:
            self.text_embeddings = np.concatenate([self.text_embeddings, text_rows])
            self._text_index = None
        for entry, pref in zip(entries, preferences, strict=True):
            self.entries.append(entry)
            self.preferences.append(pref)
            if self._positions is not None and _entry_id(entry) is not None:
                self._positions[entry["id"]] = len(self.entries) - 1

    def _remove(self, positions: list[int]) -> None:
        keep = np.ones(len(self), dtype=bool)
        keep[positions] = False
        self.embeddings = np.ascontiguousarray(self.embeddings[keep])
        self.snippets = {k: v[keep] for k, v in self.snippets.items()}
        if self.text_embeddings is not None:
            self.text_embeddings = self.text_embeddings[keep]
            self._text_index = None
        self.entries = [e for e, k in zip(self.entries, keep, strict=True) if k]
        self.preferences = [p for p, k in zip(self.preferences, keep, strict=True) if k]
        synced = len(self._synced_prefs)
        self._synced_prefs = [p for p, k in zip(self._synced_prefs, keep[:synced], strict=True) if k]
        self._positions = None
        self._index = make_index(self._index_kind, self.dim, len(self), self._faiss_min)
        if len(self):
            self._index.add(self.embeddings)

    def _apply_cap(self) -> list[str]:
        """Evict the oldest runtime entries beyond max_entries; returns their ids."""
        if self.max_entries is None or len(self) <= self.max_entries:
            return []
        excess = len(self) - self.max_entries
        newest = len(self) - 1  # the entry just appended stays: a statement is always remembered
        victims = [n for n, e in enumerate(self.entries)
                   if n != newest and e.get("source") == RUNTIME and _entry_id(e)][:excess]
        if not victims:
            return []
        ids = [self.entries[n]["id"] for n in victims]
        self._remove(victims)
        for i in ids:
            if i in self._appended:
                self._appended.remove(i)
            else:
                self._evicted.append(i)
        return ids

    def _mark_synced(self, root: Path | None, index: str | None, records: int, log_bytes: int = 0,
                     base_bytes: int = 0) -> None:
        """This state is the one published at `root` (index folder `index` + `records` change records)."""
        self._synced = None if root is None else (Path(root).resolve(), index, records)
        self._synced_prefs = list(self.preferences) if root is not None else []
        self._touched, self._appended, self._evicted = set(), [], []
        self._log_bytes, self._base_bytes = log_bytes, base_bytes

    def _changes(self) -> dict:
        """What changed since the synced state: overwritten entries (found by their preference object or
        by the δ rule), appended entries (with their rows) and evicted ones."""
        synced = len(self._synced_prefs)
        changed = {n for n in range(synced) if self.preferences[n] is not self._synced_prefs[n]}
        changed |= {p for ref in self._touched if (p := self._position(ref)) is not None and p < synced}
        sets = []
        for n in sorted(changed):
            check_preference_values(self.preferences[n].to_dict(), n)
            self.entries[n] = dict(self.entries[n], preference=self.preferences[n].to_dict())
            sets.append((self._ref(n), self._synced_prefs[n], self.entries[n], self.preferences[n]))
        appended = [self._position(i) for i in self._appended]
        rows = {"embeddings": self.embeddings[appended]}
        if self.text_embeddings is not None:
            rows["text_embeddings"] = np.asarray(self.text_embeddings[appended], np.float32)
        rows |= {f"snippet/{k}": v[appended] for k, v in self.snippets.items()}
        return {"evict": list(self._evicted), "set": sets, "append": [self.entries[p] for p in appended],
                "append_preferences": [self.preferences[p] for p in appended], "rows": rows}

    @staticmethod
    def _ops(changes: dict) -> list:
        return ([{"op": "evict", "ref": r} for r in changes["evict"]]
                + [{"op": "set", "ref": ref, "entry": entry} for ref, _, entry, _ in changes["set"]]
                + [{"op": "append", "entry": entry} for entry in changes["append"]])

    def _rebase(self, changes: dict) -> tuple[list, dict]:
        """Apply another state's changes to this (newer) state; returns the change record written."""
        evicts = []
        for ref in changes["evict"]:
            if (p := self._position(ref)) is not None:
                self._remove([p])
                evicts.append(ref)
        sets = []
        for ref, old, entry, new in changes["set"]:
            p = self._position(ref)
            if p is None:  # evicted by the other writer
                continue
            merged = _merge_preference(old, new, self.preferences[p])
            self.preferences[p] = merged
            self.entries[p] = dict(entry, preference=merged.to_dict())
            sets.append((ref, old, self.entries[p], merged))
        rows = changes["rows"]
        if changes["append"]:
            self._append_rows(rows["embeddings"], {k: rows[f"snippet/{k}"] for k in self.snippets},
                              rows.get("text_embeddings"), changes["append"], changes["append_preferences"])
        ops = self._ops({"evict": evicts, "set": sets, "append": changes["append"]})
        ops += [{"op": "evict", "ref": r} for r in self._apply_cap()]
        return ops, rows

    # --- persistence ---------------------------------------------------------------------------------
    def save(self, root: str | Path | None = None, compact: bool = False) -> Path:
        """Persist the memory under `root` (default: where it was loaded from); returns the live index folder.

        To the folder it was loaded from (or last saved to), only the changes since are written, as one
        change record, merged with whatever other writers published meanwhile; the in-memory state then
        is the published one. Elsewhere (or with `compact`), a full index is written.
        """
        root = Path(root) if root is not None else self.root
        if root is None:
            raise PrefMemError("No folder to save the memory to")
        root.mkdir(parents=True, exist_ok=True)
        with write_lock(root):
            current = _current_name(root)
            _remove_leftovers(root, current)
            if current is None or self._synced is None or self._synced[0] != root.resolve():
                return self._write_index(root, current)
            folder = root / current
            records = _list_records(folder)
            changes = self._changes()
            if (current, len(records)) != self._synced[1:]:  # another writer published since
                latest = self._read(root, current, self._index_kind, self._faiss_min, self.max_entries,
                                    verify_dataset=False)
                ops, rows = latest._rebase(changes)
                self.__dict__.update(latest.__dict__)
            else:
                ops, rows = self._ops(changes), changes["rows"]
            log_bytes = self._log_bytes
            if ops:
                log_bytes += _write_record(folder, len(records) + 1, ops, rows if any(
                    op["op"] == "append" for op in ops) else {})
                records.append(None)
            self._mark_synced(root, current, len(records), log_bytes, self._base_bytes)
            self.root = root
            if compact or len(records) >= MAX_CHANGE_RECORDS or log_bytes >= max(self._base_bytes, 1 << 20):
                return self._write_index(root, current)
            return folder

    def _write_index(self, root: Path, previous: str | None) -> Path:
        """Write the whole state as a new index folder and publish it (the caller holds the lock)."""
        self._changes()  # entries follow their preference objects
        check_keys(self.embeddings)
        if self.text_embeddings is not None:
            check_keys(self.text_embeddings, "text key", allow_zero=True)
        check_finite(self.snippets)
        for n, entry in enumerate(self.entries):
            check_preference_values(entry.get("preference", {}), n)
        version = f"index-{uuid.uuid4().hex[:12]}"
        tmp = root / f".{version}.partial"
        tmp.mkdir()
        tensors = {"embeddings": self.embeddings}
        if self.text_embeddings is not None:
            tensors["text_embeddings"] = np.ascontiguousarray(self.text_embeddings, np.float32)
        blobs = {"embeddings.safetensors": save(tensors),
                 "snippets.safetensors": save({k: np.ascontiguousarray(v) for k, v in self.snippets.items()}),
                 "entries.json": json.dumps(self.entries).encode()}
        same_root = self._synced is not None and self._synced[0] == root.resolve()
        dataset = (self.manifest.get("dataset_checksum") if same_root and "dataset_checksum" in self.manifest
                   else _dataset_checksum(root))
        manifest = {k: v for k, v in self.manifest.items() if k not in ("checksum", "dataset_checksum")}
        manifest.update(format_version=FORMAT_VERSION, count=len(self), dim=self.dim,
                        text_dim=None if self.text_embeddings is None else int(self.text_embeddings.shape[1]),
                        checksum_scheme=CHECKSUM_SCHEME)
        if dataset is not None:
            manifest["dataset_checksum"] = dataset
        manifest["checksum"] = _index_checksum(blobs, manifest, CHECKSUM_SCHEME)
        blobs["manifest.json"] = json.dumps(manifest, indent=2).encode()
        for name, data in blobs.items():  # durable before visible
            with open(tmp / name, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, root / version)
        _fsync_dir(root)
        _atomic_write(root / "CURRENT", version.encode())
        self.manifest, self.root = manifest, root
        self._mark_synced(root, version, 0, 0, sum(len(b) for b in blobs.values()))
        for stale in root.glob("index-*"):  # keep the live and the previous index (a reader may be in it)
            if stale.name not in (version, previous):
                _remove_tree(stale)
        return root / version

    @classmethod
    def load(cls, root: str | Path, index_kind: str = "auto", faiss_min_entries: int = 20_000,
             max_entries: int | None = None) -> "PrefMem":
        """Read the live state of the memory at `root`. A writer publishing meanwhile may remove the
        index being read: the read then starts again from the new `CURRENT`."""
        root = Path(root)
        if not (root / "CURRENT").is_file():
            raise PrefMemError(f"{root} is not a PrefMem folder (no CURRENT file); build one with "
                               "`lerobot-ragdiff-memory build`")
        for _ in range(LOAD_ATTEMPTS):
            name = _current_name(root)
            try:
                return cls._read(root, name, index_kind, faiss_min_entries, max_entries)
            except OSError as err:
                try:
                    moved = _current_name(root) != name
                except OSError:
                    moved = True
                if not moved:
                    raise PrefMemError(f"Memory index {root / name} cannot be read: {err}") from err
        raise PrefMemError(f"The memory {root} kept changing while it was read ({LOAD_ATTEMPTS} attempts)")

    @classmethod
    def _read(cls, root: Path, name: str, index_kind: str, faiss_min_entries: int, max_entries: int | None,
              verify_dataset: bool = True) -> "PrefMem":
        """The state published as index `name` plus its change records. OSError: the folder went away."""
        folder = root / name
        if folder.is_symlink() or not folder.is_dir():
            if folder.is_symlink() or folder.exists():
                raise PrefMemError(f"CURRENT names {name!r}, which is not a folder of the memory {root}")
            raise FileNotFoundError(folder)
        blobs = {n: (folder / n).read_bytes() for n in (*INDEX_FILES, "manifest.json")}
        try:
            manifest = json.loads(blobs["manifest.json"])
            if not isinstance(manifest, dict):
                raise ValueError("the manifest is not an object")
        except ValueError as err:
            raise PrefMemError(f"Memory index {folder} cannot be read: {err}") from err
        scheme = manifest.get("checksum_scheme", 1)
        if scheme not in (1, CHECKSUM_SCHEME) or _index_checksum(blobs, manifest, scheme) != manifest.get("checksum"):
            raise PrefMemError(f"Memory index {folder} is corrupt: checksum mismatch")
        if manifest.get("format_version") != FORMAT_VERSION:
            raise PrefMemError(f"Memory format {manifest.get('format_version')} is not supported "
                               f"(expected {FORMAT_VERSION})")
        if (verify_dataset and "dataset_checksum" in manifest
                and _dataset_checksum(root) != manifest["dataset_checksum"]):
            raise PrefMemError(f"The dataset of the memory {root} is corrupt or missing: checksum mismatch")
        try:
            tensors = safetensors_load(blobs["embeddings.safetensors"])
            snippets = safetensors_load(blobs["snippets.safetensors"])
            entries = json.loads(blobs["entries.json"])
        except Exception as err:  # noqa: BLE001  (any unreadable file means a corrupt memory)
            raise PrefMemError(f"Memory index {folder} cannot be read: {err}") from err
        if not isinstance(entries, list) or "embeddings" not in tensors:
            raise PrefMemError(f"Memory index {folder} is malformed")
        records, log_bytes = [], 0
        for _, digest, path in _list_records(folder):
            ops, rec_tensors, size = _read_record(path, digest)
            records.append((path.name, ops, rec_tensors))
            log_bytes += size
        if not folder.is_dir():  # removed while its records were listed
            raise FileNotFoundError(folder)
        embeddings, text, snippets, entries = _replay(tensors["embeddings"], tensors.get("text_embeddings"),
                                                     snippets, entries, records)
        memory = cls(embeddings, snippets, entries, manifest, text, root, index_kind, faiss_min_entries, max_entries)
        memory._mark_synced(root, name, len(records), log_bytes, sum(len(blobs[n]) for n in INDEX_FILES))
        return memory

    # --- Hub ----------------------------------------------------------------------------------------
    def push_to_hub(self, repo_id: str, private: bool | None = None, commit_message: str = "Upload PrefMem") -> str:
        from huggingface_hub import HfApi

        if self.root is None:
            raise PrefMemError("Save the memory to a folder before pushing it")
        api = HfApi()
        api.create_repo(repo_id, repo_type="dataset", private=private, exist_ok=True)
        info = api.upload_folder(repo_id=repo_id, repo_type="dataset", folder_path=str(self.root),
                                 commit_message=commit_message, ignore_patterns=[".*", "**/.*"])
        return getattr(info, "commit_url", str(info))

    @classmethod
    def from_pretrained(cls, source: str, revision: str | None = None, **kwargs) -> "PrefMem":
        """Load from a local folder, or download a dataset repo from the Hub (or its local cache)."""
        if Path(source).is_dir():
            return cls.load(source, **kwargs)
        check_revision(revision)
        from huggingface_hub import snapshot_download
        from huggingface_hub.errors import HFValidationError, HfHubHTTPError, LocalEntryNotFoundError

        try:
            folder = snapshot_download(repo_id=source, repo_type="dataset", revision=revision)
        except (HFValidationError, HfHubHTTPError, LocalEntryNotFoundError) as err:
            at = f" at {revision!r}" if revision else ""
            raise PrefMemError(f"No memory at {source!r}: there is no such local folder, and it cannot be "
                               f"fetched as a Hub dataset repo{at} ({err})") from err
        return cls.load(folder, **kwargs)
