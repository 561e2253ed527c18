"""Jobs for `tests/test_bench.py`'s test of `bench.parallel`: module-level, so spawned workers can import them."""

import time


def episodes(n: int, seconds: float = 0.0, progress=None) -> int:
    for _ in range(n):
        progress.update(1)
    time.sleep(seconds)
    return n


def failing(progress=None) -> int:
    raise RuntimeError("cell failed")
