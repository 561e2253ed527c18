"""The change log's meaning: the ops of a change record, their replay onto an index, and the merge of
one writer's preference changes onto another's (the files themselves: memory/persistence.py).

A record's ops are `{"op": "append", "entry": ...}`, `{"op": "set", "ref": ..., "entry": ...}` and
`{"op": "evict", "ref": ...}`; a ref is a runtime entry's `id`, or the position of an entry without one.
"""

import numpy as np

from ..preferences import Preference
from .errors import PrefMemError

__all__ = ["change_ops", "entry_id", "merge_preference", "replay"]


def entry_id(entry) -> str | None:
    value = entry.get("id") if isinstance(entry, dict) else None
    return value if isinstance(value, str) else None


def replay(embeddings, text_embeddings, snippets: dict, entries: list, records: list):
    """The state after the change records [(name, ops, tensors)]: one concatenation, whatever their
    number. Entries are addressed by their `id` (runtime entries) or position (the others, which
    precede every runtime entry with an id and are never evicted, so their positions never move)."""
    entries, alive = list(entries), [True] * len(entries)
    ids = {i: n for n, e in enumerate(entries) if (i := entry_id(e)) is not None}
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
                if (i := entry_id(entry)) is not None:
                    ids[i] = len(entries) - 1
                appended += 1
            elif kind in ("set", "evict"):
                ref = op.get("ref")
                if isinstance(ref, str):
                    pos = ids.get(ref)
                elif isinstance(ref, int) and not isinstance(ref, bool) and 0 <= ref < len(entries) \
                        and kind == "set" and entry_id(entries[ref]) is None:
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


def merge_preference(old: Preference, new: Preference, latest: Preference) -> Preference:
    """Three-way merge: the fields this writer changed (old -> new) applied to the latest state."""
    old_d, new_d, out = old.to_dict(), new.to_dict(), latest.to_dict()
    for key in set(old_d) | set(new_d):
        if old_d.get(key) != new_d.get(key):
            if key in new_d:
                out[key] = new_d[key]
            else:
                out.pop(key, None)
    return Preference.from_dict(out)


def change_ops(changes: dict) -> list:
    """The ops of a change record: evictions, then overwritten entries, then appended ones."""
    return ([{"op": "evict", "ref": r} for r in changes["evict"]]
            + [{"op": "set", "ref": ref, "entry": entry} for ref, _, entry, _ in changes["set"]]
            + [{"op": "append", "entry": entry} for entry in changes["append"]])
