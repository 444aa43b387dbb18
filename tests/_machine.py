"""What a benchmark ran on, so that figures from different machines can be compared.

Absolute timings (the replay's real-time factor, ms per frame) move with the processor; benchmarks
put :func:`describe_machine` beside them. Two fixed reference workloads time the machine itself: a
pure-Python loop (what the replay and sync nodes mostly spend) and a float32 matrix product on the
torch threads' BLAS (what convolutions mostly spend). A run whose reference times are twice another's
ran on a machine about half as fast.
"""

from __future__ import annotations

import os
import platform
import time

import numpy as np


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _python_loop_ms(n: int = 1_000_000) -> float:
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        s = 0
        for i in range(n):
            s += i
        best = min(best, time.perf_counter() - t0)
    return best * 1000.0


def _matmul_ms(size: int = 512) -> float:
    a = np.random.default_rng(0).random((size, size), dtype=np.float32)
    a @ a
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        a @ a
        best = min(best, time.perf_counter() - t0)
    return best * 1000.0


def describe_machine() -> dict:
    """The processor, its load and two reference timings.

    Returns
    -------
    dict
        ``cpu_model``, ``cpus``, ``load_avg_1min``, ``python_loop_1m_ms`` (best of 3, one million
        additions in a Python loop) and ``matmul_512_f32_ms`` (best of 5, numpy).
    """
    return {"cpu_model": _cpu_model(), "cpus": os.cpu_count(), "load_avg_1min": round(os.getloadavg()[0], 2),
            "python_loop_1m_ms": round(_python_loop_ms(), 1), "matmul_512_f32_ms": round(_matmul_ms(), 2)}
