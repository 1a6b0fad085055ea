"""Fair, bounded job queues with request batching (Studio mode).

- **Fairness.** Each client (its CURVE key when it has one, else its connection) has its own
  FIFO; the queues are served round-robin, so one artist's hundred queued jobs delay another
  artist's single job by at most one job per execution slot.
- **Bounds.** Admission counts queued plus running jobs, per client and in total. Over either
  bound the job is refused with `busy` and a retry-after hint estimated from recent service
  times, so the daemon never builds an unbounded queue.
- **Batching.** An op registered with `batch=fn` is taken together with compatible jobs (the
  same op and batch key) from the heads of all clients' queues, round-robin, up to
  `max_batch`, waiting at most `max_wait` seconds for the batch to fill.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import Any

from daemon import ops


@dataclass(eq=False)
class Task:
    """One queued or running job and the bookkeeping the scheduler needs for it."""

    job: ops.Job
    operation: ops.Operation
    identity: bytes  # the ROUTER identity replies go to
    owner: str  # the fairness key: CURVE public key, or the connection's identity
    batch_key: Hashable | None = None  # None: never batched
    submitted: float = field(default_factory=time.monotonic)
    started: float | None = None
    codec: str | None = None  # the codec the result goes back in (the request's `accept`)

    @property
    def key(self) -> tuple[bytes, str]:
        return (self.identity, self.job.id)


class Busy(Exception):
    """Admission refused; `retry_after` is a hint in seconds."""

    def __init__(self, message: str, retry_after: float, scope: str) -> None:
        super().__init__(message)
        self.message = message
        self.retry_after = retry_after
        self.scope = scope


def default_batch_key(job: ops.Job) -> Hashable:
    """Jobs whose buffers have the same names, dtypes and shapes can be stacked."""
    return tuple(sorted((n, str(a.dtype), a.shape) for n, a in job.buffers.items()))


class FairQueue:
    """Per-owner FIFOs served round-robin, with batching of compatible heads."""

    def __init__(self, name: str, max_batch: int = 1, max_wait: float = 0.0) -> None:
        self.name = name
        self.max_batch = max(1, max_batch)
        self.max_wait = max(0.0, max_wait)
        self._queues: OrderedDict[str, deque[Task]] = OrderedDict()  # order = round-robin
        self._cond = threading.Condition()
        self._closed = False
        self._depth = 0

    def put(self, task: Task) -> None:
        with self._cond:
            self._queues.setdefault(task.owner, deque()).append(task)
            self._depth += 1
            self._cond.notify()

    def close(self) -> list[Task]:
        """Stop serving; returns the tasks that were still queued."""
        with self._cond:
            self._closed = True
            left = [t for q in self._queues.values() for t in q]
            self._queues.clear()
            self._depth = 0
            self._cond.notify_all()
            return left

    def depth(self) -> int:
        return self._depth

    def depths(self) -> dict[str, int]:
        with self._cond:
            return {owner: len(q) for owner, q in self._queues.items()}

    def remove(self, pred: Callable[[Task], bool]) -> list[Task]:
        """Take queued tasks out (cancel, disconnect); they never run."""
        out: list[Task] = []
        with self._cond:
            for owner in list(self._queues):
                q = self._queues[owner]
                keep = deque(t for t in q if not pred(t))
                out.extend(t for t in q if pred(t))
                if keep:
                    self._queues[owner] = keep
                else:
                    del self._queues[owner]
            self._depth -= len(out)
        return out

    def _pop_next(self) -> Task:
        owner, q = next(iter(self._queues.items()))
        task = q.popleft()
        del self._queues[owner]
        if q:  # the owner goes to the back of the round
            self._queues[owner] = q
        self._depth -= 1
        return task

    def _gather(self, batch: list[Task]) -> None:
        """Add compatible queue heads, one per owner per pass, round-robin."""
        first = batch[0]
        while len(batch) < self.max_batch:
            added = False
            for owner in list(self._queues):
                q = self._queues[owner]
                head = q[0]
                if head.operation is first.operation and head.batch_key == first.batch_key:
                    batch.append(q.popleft())
                    self._depth -= 1
                    added = True
                    del self._queues[owner]
                    if q:
                        self._queues[owner] = q
                    if len(batch) >= self.max_batch:
                        return
            if not added:
                return

    def take(self, timeout: float = 0.5) -> list[Task]:
        """The next task, or a batch of compatible ones; [] on timeout or when closed."""
        with self._cond:
            if not self._queues and not self._closed:
                self._cond.wait(timeout)
            if not self._queues or self._closed:
                return []
            batch = [self._pop_next()]
            if batch[0].batch_key is None or self.max_batch == 1:
                return batch
            self._gather(batch)
            deadline = time.monotonic() + self.max_wait
            while len(batch) < self.max_batch and not self._closed:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
                if self._queues:
                    self._gather(batch)
            return batch


class Scheduler:
    """Admission control over a set of FairQueues (one per kind of execution slot)."""

    def __init__(
        self,
        max_per_client: int,
        max_total: int,
        slots: int,
    ) -> None:
        self.max_per_client = max_per_client
        self.max_total = max_total
        self.slots = max(1, slots)
        self._lock = threading.Lock()
        self._per_owner: dict[str, int] = {}
        self._total = 0
        self._peak = 0  # the most jobs ever admitted at once (<= max_total)
        self._service = 0.2  # running mean of seconds per job, for retry-after hints

    def admit(self, task: Task) -> None:
        """Count the task in, or raise Busy naming the bound that was hit."""
        with self._lock:
            mine = self._per_owner.get(task.owner, 0)
            if mine >= self.max_per_client:
                # Round-robin: one of this client's jobs ends about once per round of owners.
                wait = self._hint(math.ceil(len(self._per_owner) / self.slots))
                raise Busy(
                    f"{mine} jobs already queued or running for this client (limit "
                    f"{self.max_per_client}); retry after {wait:.2f} s, when one has finished",
                    wait,
                    "client",
                )
            if self._total >= self.max_total:
                wait = self._hint(1)  # a slot opens within about one service time
                raise Busy(
                    f"the daemon has {self._total} jobs queued or running (limit "
                    f"{self.max_total}); retry after {wait:.2f} s",
                    wait,
                    "daemon",
                )
            self._per_owner[task.owner] = mine + 1
            self._total += 1
            self._peak = max(self._peak, self._total)

    def done(self, task: Task, seconds: float | None = None) -> None:
        with self._lock:
            left = self._per_owner.get(task.owner, 0) - 1
            if left > 0:
                self._per_owner[task.owner] = left
            else:
                self._per_owner.pop(task.owner, None)
            self._total = max(0, self._total - 1)
            if seconds is not None:
                self._service = 0.9 * self._service + 0.1 * seconds

    def _hint(self, rounds: int) -> float:
        return round(min(30.0, max(0.05, self._service * max(1, rounds))), 3)

    def totals(self) -> dict[str, Any]:
        with self._lock:
            return {
                "jobs": self._total,
                "peak": self._peak,
                "clients": len(self._per_owner),
                "mean_service_ms": round(1000 * self._service, 1),
            }
