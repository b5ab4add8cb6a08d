"""Decoding batches ahead of the training loop in background threads.

A `Prefetcher` owns two thread pools: one loads the items of a batch in parallel (file decoding
releases the GIL), one stacks each finished batch, so the consumer only picks batches up. It works
on any plan of jobs; `train.data.Dataset` gives it planned batches of sample indices.
"""

from __future__ import annotations

import concurrent.futures
import enum
import threading
from collections import deque
from collections.abc import Callable, Generator, Iterable, Sequence
from typing import TypeVar

Job = TypeVar("Job")
Item = TypeVar("Item")
Loaded = TypeVar("Loaded")
Batch = TypeVar("Batch")

THREAD_PREFIX = "hafmat-data"


class _End(enum.Enum):
    """The end-of-stream marker of `next(plan, ...)`: an enum member, so its type is not Job."""

    END = enum.auto()


class Prefetcher:
    """Thread pools that load and assemble batches `depth` jobs ahead of the consumer.

    The pools start on first use and stop with `close` (which cancels pending loads); a closed
    prefetcher refuses new streams with RuntimeError.

    Args:
        workers: threads that load items.
        owner: what to call the owner in the error after `close` (e.g. the dataset's repr).
    """

    def __init__(self, workers: int, owner: str = "Prefetcher"):
        self.workers = workers
        self.owner = owner
        self._lock = threading.Lock()
        self._pools: tuple[concurrent.futures.ThreadPoolExecutor, ...] | None = None
        self._closed = False

    def _executors(self) -> tuple[concurrent.futures.ThreadPoolExecutor, ...]:
        with self._lock:
            if self._closed:
                raise RuntimeError(f"{self.owner} is closed")
            if self._pools is None:
                self._pools = (
                    concurrent.futures.ThreadPoolExecutor(self.workers, f"{THREAD_PREFIX}-load"),
                    concurrent.futures.ThreadPoolExecutor(1, f"{THREAD_PREFIX}-stack"),
                )
            return self._pools

    def stream(
        self,
        jobs: Iterable[Job],
        items: Callable[[Job], Sequence[Item]],
        load: Callable[[Item], Loaded],
        assemble: Callable[[Job, list[Loaded]], Batch],
        depth: int,
    ) -> Generator[tuple[Job, Batch], None, None]:
        """`(job, assemble(job, [load(i) for i in items(job)]))` for each job, in order.

        Args:
            jobs: the plan, consumed lazily.
            items: the items one job loads.
            load: loads one item (in a worker thread); an exception surfaces when its batch is
                reached.
            assemble: builds the batch from the loaded items (in the stacking thread).
            depth: jobs loaded ahead of the one being handed out (0: everything in the caller).

        Returns:
            An iterator; closing it cancels the loads still pending.
        """
        if depth == 0:
            for job in jobs:
                yield job, assemble(job, [load(item) for item in items(job)])
            return
        plan = iter(jobs)
        pending: deque = deque()

        def submit(job: Job) -> None:
            load_pool, stack_pool = self._executors()
            loads = [load_pool.submit(load, item) for item in items(job)]
            batch = stack_pool.submit(lambda: assemble(job, [f.result() for f in loads]))
            pending.append((job, batch, loads))

        try:
            # The batch being handed out plus `depth` more are in flight.
            for job in plan:
                submit(job)
                if len(pending) > depth:
                    break
            while pending:
                job, batch, _ = pending.popleft()
                following = next(plan, _End.END)
                if following is not _End.END:
                    submit(following)
                yield job, batch.result()
        finally:
            for _, batch, loads in pending:
                batch.cancel()
                for future in loads:
                    future.cancel()

    def close(self) -> None:
        """Stop the threads, cancelling pending loads; later streams raise RuntimeError."""
        with self._lock:
            self._closed = True
            pools, self._pools = self._pools, None
        for pool in pools or ():
            pool.shutdown(wait=True, cancel_futures=True)
