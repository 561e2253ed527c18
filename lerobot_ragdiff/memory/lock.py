"""The single-writer lock of a memory folder.

Every write to a memory (a full index, a change record, the clean-up of stale folders) holds an
exclusive lock on `<memory>/.lock` (`filelock`, which huggingface_hub depends on: an OS file lock the
kernel releases when a killed writer's process dies). Readers take no lock: published folders and
change records are immutable, so a reader sees either the previous or the next state.
"""

from contextlib import contextmanager
from pathlib import Path

from filelock import FileLock, Timeout

from .errors import PrefMemError

LOCK_NAME = ".lock"


@contextmanager
def write_lock(root: Path, timeout: float = 120.0):
    lock = FileLock(str(Path(root) / LOCK_NAME), timeout=timeout)
    try:
        lock.acquire()
    except Timeout as err:
        raise PrefMemError(f"Another writer has held the memory {root} for over {timeout:.0f} s "
                           f"(lock file {Path(root) / LOCK_NAME})") from err
    try:
        yield
    finally:
        lock.release()
