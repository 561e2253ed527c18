"""Jobs for `tests/test_bench.py`'s test of `bench.parallel`: module-level, so spawned workers can import them."""


def episodes(n: int, progress=None) -> int:
    for _ in range(n):
        progress.update(1)
    return n


def failing(progress=None) -> int:
    raise RuntimeError("cell failed")
