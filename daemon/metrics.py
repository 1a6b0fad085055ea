"""Counters and latency percentiles for the `stats` op (bounded memory: a window per op)."""

from __future__ import annotations

import threading
from collections import Counter, defaultdict, deque
from typing import Any

import numpy as np

WINDOW = 2048  # latencies kept per op for the percentiles


def percentiles(values: list[float] | deque[float]) -> dict[str, float]:
    if not values:
        return {}
    arr = np.asarray(values, dtype=np.float64) * 1000.0
    p50, p90, p99 = np.percentile(arr, [50, 90, 99])
    return {"p50_ms": round(p50, 2), "p90_ms": round(p90, 2), "p99_ms": round(p99, 2)}


class Metrics:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._count: Counter[str] = Counter()
        self._outcomes: dict[str, Counter[str]] = defaultdict(Counter)
        self._latency: dict[str, deque[float]] = defaultdict(lambda: deque(maxlen=WINDOW))
        self._wait: dict[str, deque[float]] = defaultdict(lambda: deque(maxlen=WINDOW))
        self._batches: dict[str, Counter[int]] = defaultdict(Counter)
        self._busy: Counter[str] = Counter()

    def job_done(self, op: str, outcome: str, seconds: float, waited: float) -> None:
        """outcome: "ok" or an error code; seconds: submit to reply; waited: time queued."""
        with self._lock:
            self._count[op] += 1
            self._outcomes[op][outcome] += 1
            self._latency[op].append(seconds)
            self._wait[op].append(waited)

    def batch(self, op: str, size: int) -> None:
        with self._lock:
            self._batches[op][size] += 1

    def busy(self, scope: str) -> None:
        with self._lock:
            self._busy[scope] += 1

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            ops = {}
            for op, n in sorted(self._count.items()):
                sizes = self._batches.get(op, Counter())
                runs = sum(sizes.values())
                ops[op] = {
                    "jobs": n,
                    "outcomes": dict(self._outcomes[op]),
                    "latency": percentiles(self._latency[op]),
                    "queue_wait": percentiles(self._wait[op]),
                    "batches": {str(k): v for k, v in sorted(sizes.items())},
                    "mean_batch": round(sum(k * v for k, v in sizes.items()) / runs, 2)
                    if runs
                    else None,
                }
            return {"ops": ops, "busy": dict(self._busy)}
