"""The one parallel map: a function over items on worker processes, in order, with a progress bar."""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from .progress import progress as progress_bar


def default_workers() -> int:
    """Return the number of worker processes to use by default: one per core, at most 2 (this machine's size)."""
    return min(2, os.cpu_count() or 1)


def parallel_map(fn: Callable[[Any], Any], items: Sequence, *, desc: str, unit: str = "item", progress: bool = True,
                 workers: int | None = None, initializer: Callable | None = None, initargs: Iterable = (),
                 chunksize: int = 1) -> list:
    """Return [fn(item) for item in items], computed on worker processes, in the items' order.

    A progress bar (tqdm, on stderr) counts finished items unless ``progress`` is False.
    ``initializer(*initargs)`` runs once in each worker (e.g. to load models there).
    A Ctrl-C stops the workers at once (the pool is terminated, not drained), so an interrupted
    sweep returns within a second however long its items take.
    """
    out = []
    with multiprocessing.Pool(workers or default_workers(), initializer=_worker_init,
                              initargs=(initializer, tuple(initargs))) as pool:
        for r in progress_bar(pool.imap(fn, items, chunksize=chunksize), total=len(items), desc=desc, unit=unit,
                              enabled=progress):
            out.append(r)
    return out  # leaving the block terminates the workers, also on KeyboardInterrupt


def _worker_init(initializer: Callable | None, initargs: tuple) -> None:
    """Ignore SIGINT in a worker (the parent handles Ctrl-C and terminates the pool), then run initializer."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if initializer is not None:
        initializer(*initargs)
