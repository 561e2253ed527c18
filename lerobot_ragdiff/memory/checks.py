"""Validation of what enters a memory or is read from one: every failure is a `PrefMemError` that
names the entry (or the name) at fault."""

import math
import re
from pathlib import PurePosixPath

import numpy as np

from .errors import PrefMemError

# Keys are L2-normalised by the encoders; cosine similarity is their inner product, so a key of any
# other length would win (or lose) every retrieval.
KEY_NORM_TOLERANCE = 1e-3
INDEX_FOLDER = re.compile(r"index-[0-9A-Za-z_-]{1,64}")


def check_keys(keys: np.ndarray, what: str = "key", first: int = 0, allow_zero: bool = False) -> None:
    """Keys (n, D): finite and unit-norm within KEY_NORM_TOLERANCE (zero rows too, with `allow_zero`:
    text keys of entries without an instruction). `first`: the entry index of row 0, for the error."""
    keys = np.asarray(keys)
    if keys.ndim != 2:
        raise PrefMemError(f"{what}s must be a (entries, dim) array, got shape {keys.shape}")
    if not keys.size:
        return
    finite = np.isfinite(keys).all(axis=1)
    if not finite.all():
        raise PrefMemError(f"Entry {first + int(np.argmin(finite))}: its {what} is not finite")
    norms = np.linalg.norm(keys.astype(np.float64), axis=1)
    bad = np.abs(norms - 1.0) > KEY_NORM_TOLERANCE
    if allow_zero:
        bad &= norms > KEY_NORM_TOLERANCE
    if bad.any():
        i = int(np.argmax(bad))
        raise PrefMemError(f"Entry {first + i}: its {what} has norm {norms[i]:.6g}; keys must be unit-norm "
                           f"(within {KEY_NORM_TOLERANCE})")


def check_finite(arrays: dict[str, np.ndarray], first: int = 0) -> None:
    """Per-entry arrays (n, ...) (windows, action snippets): every value finite."""
    for name, value in arrays.items():
        value = np.asarray(value)
        if value.dtype.kind not in "fc" or not value.size:
            continue
        finite = np.isfinite(value.reshape(value.shape[0], -1)).all(axis=1)
        if not finite.all():
            raise PrefMemError(f"Entry {first + int(np.argmin(finite))}: its `{name}` snippet is not finite")


def check_preference_values(value, entry: int) -> None:
    """Every number in an entry's stored preference is finite (bools and strings pass)."""
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, dict):
            stack.extend(item.values())
        elif isinstance(item, (list, tuple)):
            stack.extend(item)
        elif isinstance(item, float) and not math.isfinite(item):
            raise PrefMemError(f"Entry {entry}: its preference holds a non-finite number ({item})")


def check_index_name(name: str) -> str:
    """What CURRENT names: one `index-<version>` folder directly inside the memory, never a path."""
    if not INDEX_FOLDER.fullmatch(name):
        raise PrefMemError(f"CURRENT names {name[:80]!r}, not an index folder of this memory "
                           "(expected `index-<version>`)")
    return name


def check_revision(revision: str | None) -> str | None:
    """A Hub revision (branch, tag, commit, `refs/pr/N`): never a path outside the repo's cache."""
    if revision is None:
        return None
    if not isinstance(revision, str) or not revision.strip():
        raise PrefMemError(f"A revision must be a non-empty string, got {revision!r}")
    parts = PurePosixPath(revision).parts
    if (revision.startswith(("/", "~")) or "\\" in revision or "\0" in revision
            or any(p in (".", "..") for p in parts) or "//" in revision):
        raise PrefMemError(f"Revision {revision!r} is not a branch, tag or commit name")
    return revision
