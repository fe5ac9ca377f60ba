"""The one timing loop of the throughput benchmarks (``throughput``, ``scenarios``,
``torchrl_env``): env-steps per second of a step function, after one warm-up call."""

from __future__ import annotations

import time
from collections.abc import Callable


def rate(step: Callable[[int], None], batch: int, seconds: float, chunk: int = 10) -> float:
    """Env-steps per second of ``step(i)``, which advances ``batch`` envs by one step: called
    with ``i = 0, 1, 2, ...`` after one warm-up call (allocations, lazy set-up) until
    ``seconds`` have passed, the clock read every ``chunk`` calls (fewer reads for fast
    steps, at most ``chunk - 1`` calls past the time)."""
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    step(0)
    n, t0 = 0, time.perf_counter()
    while True:
        for i in range(chunk):
            step(n + i)
        n += chunk
        elapsed = time.perf_counter() - t0
        if elapsed >= seconds:
            return n * batch / elapsed
