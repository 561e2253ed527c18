"""A memory folder's files: index folders, the `CURRENT` pointer, checksums, change records, clean-up.

The layout and the write protocol are described in memory/store.py; what the ops of a change record
mean is memory/changelog.py. Every writing function here expects the caller to hold the writers' lock
(memory/lock.py); readers take no lock.
"""

import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple, TypeVar

import numpy as np
from safetensors.numpy import load as safetensors_load
from safetensors.numpy import save

from .changelog import replay
from .checks import check_index_name
from .errors import PrefMemError

__all__ = ["PublishedState", "content_digest", "current_name", "dataset_checksum", "list_records",
           "read_index", "read_live", "read_record", "remove_leftovers", "write_index", "write_record"]

FORMAT_VERSION = 1
# 1: sha256 over the three index files. 2: also over the manifest's other fields (and so over the
# dataset digest it records). Memories written with 1 still load when their checksum verifies.
CHECKSUM_SCHEME = 2
INDEX_FILES = ("embeddings.safetensors", "snippets.safetensors", "entries.json")
CHANGES = "changes"
LOAD_ATTEMPTS = 8


class PublishedState(NamedTuple):
    """What an index folder and its change records hold, replayed."""

    embeddings: np.ndarray
    text_embeddings: np.ndarray | None
    snippets: dict[str, np.ndarray]
    entries: list
    manifest: dict
    records: int  # change records replayed
    log_bytes: int  # their size
    base_bytes: int  # the index files' size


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


def dataset_checksum(root: Path) -> str | None:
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


def current_name(root: Path) -> str | None:
    current = root / "CURRENT"
    if not current.is_file():
        return None
    return check_index_name(current.read_text().strip())


def _record_name(seq: int, digest: str) -> str:
    return f"{seq:08d}-{digest}.safetensors"


def list_records(folder: Path) -> list[tuple[int, str, Path]]:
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


def read_record(path: Path, digest: str) -> tuple[list, dict[str, np.ndarray], int]:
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


def write_record(folder: Path, seq: int, ops: list, tensors: dict[str, np.ndarray]) -> int:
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


def remove_leftovers(root: Path, current: str | None) -> None:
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
        name = current_name(root)
        if name is None:
            return None
        checksum = str(json.loads((root / name / "manifest.json").read_text())["checksum"])
        records = list_records(root / name)
    except (OSError, ValueError, KeyError):
        return None
    if not records:
        return checksum
    return hashlib.sha256(" ".join([checksum, *(d for _, d, _ in records)]).encode()).hexdigest()




def write_index(root: Path, previous: str | None, embeddings: np.ndarray, text_embeddings: np.ndarray | None,
                snippets: dict[str, np.ndarray], entries: list, manifest: dict,
                dataset: str | None) -> tuple[str, dict, int]:
    """Write a new index folder and publish it; returns its name, its manifest and the index files'
    size. `manifest`: the fields to keep (encoder, ...), `dataset`: the copied dataset's checksum.
    Keeps the live and the `previous` index (a reader may be in it) and removes the other ones."""
    version = f"index-{uuid.uuid4().hex[:12]}"
    tmp = root / f".{version}.partial"
    tmp.mkdir()
    tensors = {"embeddings": embeddings}
    if text_embeddings is not None:
        tensors["text_embeddings"] = np.ascontiguousarray(text_embeddings, np.float32)
    blobs = {"embeddings.safetensors": save(tensors),
             "snippets.safetensors": save({k: np.ascontiguousarray(v) for k, v in snippets.items()}),
             "entries.json": json.dumps(entries).encode()}
    manifest = {k: v for k, v in manifest.items() if k not in ("checksum", "dataset_checksum")}
    manifest.update(format_version=FORMAT_VERSION, count=embeddings.shape[0], dim=embeddings.shape[1],
                    text_dim=None if text_embeddings is None else int(text_embeddings.shape[1]),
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
    for stale in root.glob("index-*"):
        if stale.name not in (version, previous):
            _remove_tree(stale)
    return version, manifest, sum(len(b) for b in blobs.values())


def read_index(root: Path, name: str, verify_dataset: bool = True) -> PublishedState:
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
            and dataset_checksum(root) != manifest["dataset_checksum"]):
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
    for _, digest, path in list_records(folder):
        ops, rec_tensors, size = read_record(path, digest)
        records.append((path.name, ops, rec_tensors))
        log_bytes += size
    if not folder.is_dir():  # removed while its records were listed
        raise FileNotFoundError(folder)
    embeddings, text, snippets, entries = replay(tensors["embeddings"], tensors.get("text_embeddings"),
                                                 snippets, entries, records)
    return PublishedState(embeddings, text, snippets, entries, manifest, len(records), log_bytes,
                          sum(len(blobs[n]) for n in INDEX_FILES))


T = TypeVar("T")


def read_live(root: Path, read: Callable[[str], T]) -> T:
    """`read(name)` of the index `CURRENT` names. A writer publishing meanwhile may remove the index
    being read (`read` raises OSError): the read then starts again from the new `CURRENT`."""
    for _ in range(LOAD_ATTEMPTS):
        name = current_name(root)
        try:
            return read(name)
        except OSError as err:
            try:
                moved = current_name(root) != name
            except OSError:
                moved = True
            if not moved:
                raise PrefMemError(f"Memory index {root / name} cannot be read: {err}") from err
    raise PrefMemError(f"The memory {root} kept changing while it was read ({LOAD_ATTEMPTS} attempts)")
