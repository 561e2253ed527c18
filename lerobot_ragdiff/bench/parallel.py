"""Benchmark cells evaluated side by side in worker processes (`lerobot-ragdiff-bench --workers=N`).

A cell is one process's work from start to end (its env, its policy, its own copy of PrefMem), so
cells run in parallel as runs over disjoint `--modes` always could. Jobs are taken from their iterator
only when a worker is free, so a check made while yielding a job (is the cell done already?) is as
fresh as in a serial loop. This process saves each result as it arrives and drives the one progress
bar from the episodes the workers report.
"""

import multiprocessing
import queue
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait


class QueueProgress:
    """What a cell sees as its `progress`: each episode's `update` goes to the parent's bar."""

    def __init__(self, episodes):
        self.episodes = episodes

    def update(self, n: int = 1) -> None:
        self.episodes.put(n)

    def set_postfix_str(self, *args, **kwargs) -> None:  # the parent's bar names the running cells
        pass


def _start_worker() -> None:
    import torch

    # Batch-1 inference of a small model gains nothing from a second thread, and each worker has a core.
    torch.set_num_threads(1)


def _run(fn: Callable, args: tuple, episodes) -> object:
    return fn(*args, progress=QueueProgress(episodes))


def _forward(episodes, progress) -> None:
    done = 0
    while True:
        try:
            done += episodes.get_nowait()
        except queue.Empty:
            break
    if done and progress is not None:
        progress.update(done)


def run_parallel(jobs: Iterable[tuple[Callable, tuple]], workers: int, on_done: Callable[[object], None],
                 progress=None) -> None:
    """Run each job `(fn, args)` as `fn(*args, progress=...)` in one of `workers` spawned processes, and
    call `on_done(result)` here as each finishes. After a failure no new job starts; the running ones
    finish and are passed on (nothing computed is lost), then the first error is raised."""
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"`workers` must be a positive integer. Got {workers!r}.")
    jobs = iter(jobs)
    context = multiprocessing.get_context("spawn")  # no forked copy of a parent's torch or GL state
    error: BaseException | None = None
    with context.Manager() as manager, ProcessPoolExecutor(
            max_workers=workers, mp_context=context, initializer=_start_worker) as pool:
        episodes = manager.Queue()
        running: set[Future] = set()

        def start_next() -> bool:
            job = next(jobs, None)
            if job is not None:
                fn, args = job
                running.add(pool.submit(_run, fn, args, episodes))
            return job is not None

        while len(running) < workers and start_next():
            pass
        while running:
            finished, _ = wait(running, timeout=0.5, return_when=FIRST_COMPLETED)
            _forward(episodes, progress)
            for future in finished:
                running.discard(future)
                try:
                    on_done(future.result())
                except Exception as err:  # noqa: BLE001 - raised below, once the running jobs are in
                    error = error or err
                if error is None:
                    start_next()
        _forward(episodes, progress)
    if error is not None:
        raise error
