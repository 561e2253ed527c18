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

Homes: this module keeps the in-memory state (query, the δ rule, the cap) and decides what a save
writes; the files are memory/persistence.py, what a change record's ops mean memory/changelog.py, the
Hub memory/hub.py.
"""

import json
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..preferences import Preference
from .changelog import change_ops, entry_id, merge_preference
from .checks import check_finite, check_keys, check_preference_values
from .errors import PrefMemError
from .hub import download_folder, push_folder
from .index import make_index
from .lock import write_lock
from .persistence import (content_digest, current_name, dataset_checksum, list_records, read_index, read_live,
                          remove_leftovers, write_index, write_record)

__all__ = ["PrefMem", "PrefMemError", "QueryResult", "content_digest"]

SNIPPET_ACTION = "action"
MAX_CHANGE_RECORDS = 1024
RUNTIME = "runtime"


@dataclass
class QueryResult:
    scores: np.ndarray  # (B, N) cosine similarities, best first
    indices: np.ndarray  # (B, N) entry indices

    @property
    def top_score(self) -> np.ndarray:
        return self.scores[:, 0]


def _check_contents(embeddings, snippets: dict, entries: list, text_embeddings, max_entries) -> np.ndarray:
    """Shapes agree, keys are finite and unit-norm, snippets finite, the cap a positive integer."""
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
    return embeddings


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


def _new_entry_rows(memory: "PrefMem", window: dict, text_key) -> tuple[dict, np.ndarray | None]:
    """The rows of the entry `update` appends: the window's snippets and the text key (zero without one)."""
    rows = {}
    for k in memory.snippets:
        value = np.asarray(window[k], dtype=memory.snippets[k].dtype)[None]
        if value.shape[1:] != memory.snippets[k].shape[1:]:
            raise PrefMemError(f"New window `{k}` has shape {value.shape[1:]}, "
                               f"memory has {memory.snippets[k].shape[1:]}")
        rows[k] = value
    check_finite({k: np.asarray(window[k])[None] for k in memory.snippets}, first=len(memory))
    text_row = None
    if memory.text_embeddings is not None:
        text_row = (np.zeros((1, memory.text_embeddings.shape[1]), np.float32) if text_key is None
                    else np.asarray(text_key, np.float32).reshape(1, -1))
        if text_row.shape[1] != memory.text_embeddings.shape[1]:
            raise PrefMemError(f"The text key has dim {text_row.shape[1]}, the memory's have "
                               f"{memory.text_embeddings.shape[1]}")
        check_keys(text_row, "text key", first=len(memory), allow_zero=True)
    return rows, text_row


class PrefMem:
    """In-memory view of a preference memory, with query, the δ update rule and persistence."""

    def __init__(self, embeddings: np.ndarray, snippets: dict[str, np.ndarray], entries: list[dict],
                 manifest: dict, text_embeddings: np.ndarray | None = None, root: Path | None = None,
                 index_kind: str = "auto", faiss_min_entries: int = 20_000, max_entries: int | None = None):
        embeddings = _check_contents(embeddings, snippets, entries, text_embeddings, max_entries)
        n = embeddings.shape[0]
        self.embeddings = np.ascontiguousarray(embeddings, dtype=np.float32)
        self.text_embeddings = text_embeddings
        self.snippets = snippets
        self.entries = entries
        parsed = {}  # entries often share a preference: parse (and check) each distinct one once
        self.preferences = [_parse_preference(e, i, parsed) for i, e in enumerate(entries)]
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
        rows, text_row = _new_entry_rows(self, window, text_key)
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
        return entry_id(self.entries[i]) or i

    def _position(self, ref) -> int | None:
        if isinstance(ref, str):
            if self._positions is None:
                self._positions = {i: n for n, e in enumerate(self.entries) if (i := entry_id(e)) is not None}
            return self._positions.get(ref)
        return ref if 0 <= ref < len(self) and entry_id(self.entries[ref]) is None else None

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
            if self._positions is not None and entry_id(entry) is not None:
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
                   if n != newest and e.get("source") == RUNTIME and entry_id(e)][:excess]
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
            current = current_name(root)
            remove_leftovers(root, current)
            if current is None or self._synced is None or self._synced[0] != root.resolve():
                return self._write_index(root, current)
            folder = root / current
            records = list_records(folder)
            changes = _changes(self)
            if (current, len(records)) != self._synced[1:]:  # another writer published since
                latest = self._read(root, current, self._index_kind, self._faiss_min, self.max_entries,
                                    verify_dataset=False)
                ops, rows = _rebase(latest, changes)
                self.__dict__.update(latest.__dict__)
            else:
                ops, rows = change_ops(changes), changes["rows"]
            log_bytes = self._log_bytes
            if ops:
                log_bytes += write_record(folder, len(records) + 1, ops, rows if any(
                    op["op"] == "append" for op in ops) else {})
                records.append(None)
            self._mark_synced(root, current, len(records), log_bytes, self._base_bytes)
            self.root = root
            if compact or len(records) >= MAX_CHANGE_RECORDS or log_bytes >= max(self._base_bytes, 1 << 20):
                return self._write_index(root, current)
            return folder

    def _write_index(self, root: Path, previous: str | None) -> Path:
        """Write the whole state as a new index folder and publish it (the caller holds the lock)."""
        _changes(self)  # entries follow their preference objects
        check_keys(self.embeddings)
        if self.text_embeddings is not None:
            check_keys(self.text_embeddings, "text key", allow_zero=True)
        check_finite(self.snippets)
        for n, entry in enumerate(self.entries):
            check_preference_values(entry.get("preference", {}), n)
        same_root = self._synced is not None and self._synced[0] == root.resolve()
        dataset = (self.manifest.get("dataset_checksum") if same_root and "dataset_checksum" in self.manifest
                   else dataset_checksum(root))
        version, manifest, base_bytes = write_index(root, previous, self.embeddings, self.text_embeddings,
                                                    self.snippets, self.entries, self.manifest, dataset)
        self.manifest, self.root = manifest, root
        self._mark_synced(root, version, 0, 0, base_bytes)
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
        return read_live(root, lambda name: cls._read(root, name, index_kind, faiss_min_entries, max_entries))

    @classmethod
    def _read(cls, root: Path, name: str, index_kind: str, faiss_min_entries: int, max_entries: int | None,
              verify_dataset: bool = True) -> "PrefMem":
        """The state published as index `name` plus its change records. OSError: the folder went away."""
        state = read_index(root, name, verify_dataset)
        memory = cls(state.embeddings, state.snippets, state.entries, state.manifest, state.text_embeddings, root,
                     index_kind, faiss_min_entries, max_entries)
        memory._mark_synced(root, name, state.records, state.log_bytes, state.base_bytes)
        return memory

    # --- Hub ----------------------------------------------------------------------------------------
    def push_to_hub(self, repo_id: str, private: bool | None = None, commit_message: str = "Upload PrefMem") -> str:
        if self.root is None:
            raise PrefMemError("Save the memory to a folder before pushing it")
        return push_folder(self.root, repo_id, private, commit_message)

    @classmethod
    def from_pretrained(cls, source: str, revision: str | None = None, **kwargs) -> "PrefMem":
        """Load from a local folder, or download a dataset repo from the Hub (or its local cache)."""
        if Path(source).is_dir():
            return cls.load(source, **kwargs)
        folder = download_folder(source, revision)
        return cls.load(folder, **kwargs)


# --- the changes since the state last published (save's side of the change log) ----------------
def _changes(memory: PrefMem) -> dict:
    """What changed since the synced state: overwritten entries (found by their preference object or
    by the δ rule), appended entries (with their rows) and evicted ones."""
    synced = len(memory._synced_prefs)
    changed = {n for n in range(synced) if memory.preferences[n] is not memory._synced_prefs[n]}
    changed |= {p for ref in memory._touched if (p := memory._position(ref)) is not None and p < synced}
    sets = []
    for n in sorted(changed):
        check_preference_values(memory.preferences[n].to_dict(), n)
        memory.entries[n] = dict(memory.entries[n], preference=memory.preferences[n].to_dict())
        sets.append((memory._ref(n), memory._synced_prefs[n], memory.entries[n], memory.preferences[n]))
    appended = [memory._position(i) for i in memory._appended]
    rows = {"embeddings": memory.embeddings[appended]}
    if memory.text_embeddings is not None:
        rows["text_embeddings"] = np.asarray(memory.text_embeddings[appended], np.float32)
    rows |= {f"snippet/{k}": v[appended] for k, v in memory.snippets.items()}
    return {"evict": list(memory._evicted), "set": sets, "append": [memory.entries[p] for p in appended],
            "append_preferences": [memory.preferences[p] for p in appended], "rows": rows}


def _rebase(memory: PrefMem, changes: dict) -> tuple[list, dict]:
    """Apply another state's changes to this (newer) state; returns the change record written."""
    evicts = []
    for ref in changes["evict"]:
        if (p := memory._position(ref)) is not None:
            memory._remove([p])
            evicts.append(ref)
    sets = []
    for ref, old, entry, new in changes["set"]:
        p = memory._position(ref)
        if p is None:  # evicted by the other writer
            continue
        merged = merge_preference(old, new, memory.preferences[p])
        memory.preferences[p] = merged
        memory.entries[p] = dict(entry, preference=merged.to_dict())
        sets.append((ref, old, memory.entries[p], merged))
    rows = changes["rows"]
    if changes["append"]:
        memory._append_rows(rows["embeddings"], {k: rows[f"snippet/{k}"] for k in memory.snippets},
                            rows.get("text_embeddings"), changes["append"], changes["append_preferences"])
    ops = change_ops({"evict": evicts, "set": sets, "append": changes["append"]})
    ops += [{"op": "evict", "ref": r} for r in memory._apply_cap()]
    return ops, rows
