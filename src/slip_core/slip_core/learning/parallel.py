"""The one parallel map: a function over items on worker processes, in order, with a progress bar."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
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
    """
    out = []
    with ProcessPoolExecutor(workers or default_workers(), initializer=initializer, initargs=tuple(initargs)) as ex:
        for r in progress_bar(ex.map(fn, items, chunksize=chunksize), total=len(items), desc=desc, unit=unit,
                              enabled=progress):
            out.append(r)
    return out
