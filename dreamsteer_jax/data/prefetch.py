"""Background prefetching of a deterministic batch function.

``Prefetcher(get_batch, workers=4, depth=8)`` is itself a ``get_batch(step)``: when asked for step
s it returns ``get_batch(s)`` and keeps steps s+1 .. s+depth being built on worker threads, so the
host assembles the next batches while the accelerator trains on this one. ``get_batch`` must be a
pure function of ``step`` (``data.loader.WindowLoader.batch`` is), which makes the result
independent of thread timing: a prefetched run sees exactly the batches an unprefetched one would.
NumPy releases the GIL while it copies window slices out of the memory-mapped shards, so threads
overlap that work.
"""

from __future__ import annotations

import concurrent.futures as cf
import threading
from typing import Any, Callable


class Prefetcher:
    """A ``step -> batch`` callable that computes upcoming steps ahead on a thread pool."""

    def __init__(self, get_batch: Callable[[int], Any], workers: int = 4, depth: int = 8):
        if workers < 1 or depth < 1:
            raise ValueError(f"Prefetcher: workers and depth must be >= 1, got workers={workers}, depth={depth}")
        self._fn, self._depth = get_batch, depth
        self._pool = cf.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="prefetch")
        self._pending: dict[int, cf.Future] = {}
        self._lock = threading.Lock()

    def __call__(self, step: int) -> Any:
        with self._lock:
            for s in [s for s in self._pending if s < step or s > step + self._depth]:
                self._pending.pop(s).cancel()  # a jump (resume, other order): drop stale work
            for s in range(step, step + self._depth + 1):
                if s not in self._pending:
                    self._pending[s] = self._pool.submit(self._fn, s)
            future = self._pending.pop(step)
        return future.result()

    def close(self) -> None:
        with self._lock:
            for f in self._pending.values():
                f.cancel()
            self._pending.clear()
        self._pool.shutdown(wait=False, cancel_futures=True)

    def __enter__(self) -> "Prefetcher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
