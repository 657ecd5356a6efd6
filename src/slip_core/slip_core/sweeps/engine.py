"""The one parallel engine: tasks as Dask futures on a local or remote cluster, with a progress bar.

:class:`Engine` says where work runs: by default a ``LocalCluster`` of one single-threaded worker
process per core, started and closed around the work; with ``scheduler="tcp://HOST:8786"`` an
existing cluster, whose workers must run the same slip_core code (checked on connect).
:func:`parallel_map` is the map every sweep, evaluation, dataset and law tabulation goes through.

Workers that die are replaced and their tasks re-run by Dask; a task's inputs travel with it (the
shared context is itself a task, so Dask can recompute it), never as paths on the client's disk.
A Ctrl-C closes the cluster at once.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from importlib import metadata
from typing import Any

from .progress import progress as progress_bar

#: Dask's own log level in the client and the workers (its INFO lines would bury the progress bar).
DASK_LOG_LEVEL = logging.ERROR


class EngineError(ConnectionError):
    """The cluster could not be reached or runs other code than the client."""


def default_workers() -> int:
    """Return the number of local worker processes by default: one per core."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def code_version() -> str:
    """Return slip_core's version and the sha256 (first 12 hex) of its source files, e.g. '0.3.0+3f2a9c1b4d5e'."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    h = hashlib.sha256()
    for d, dirs, files in sorted(os.walk(root)):
        dirs.sort()
        for f in sorted(files):
            if f.endswith(".py"):
                h.update(os.path.relpath(os.path.join(d, f), root).encode())
                with open(os.path.join(d, f), "rb") as fh:
                    h.update(fh.read())
    try:
        v = metadata.version("slip_core")
    except metadata.PackageNotFoundError:
        v = "0"
    return f"{v}+{h.hexdigest()[:12]}"


class Engine:
    """Where parallel work runs: ``Engine()`` a local cluster per use; ``with Engine(...) as e`` one for a block."""

    def __init__(self, scheduler: str | None = None, workers: int | None = None) -> None:
        self.scheduler = scheduler
        self.workers = workers or default_workers()
        self._client = None
        self._cluster = None

    def __enter__(self) -> Engine:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def client(self):
        """Return the live dask.distributed Client (start() first)."""
        if self._client is None:
            raise EngineError("the engine is not started")
        return self._client

    def start(self) -> None:
        """Start the local cluster, or connect to the scheduler and check its workers' code."""
        if self._client is not None:
            return
        from dask.distributed import Client, LocalCluster

        logging.getLogger("distributed").setLevel(DASK_LOG_LEVEL)
        if self.scheduler:
            try:
                self._client = Client(self.scheduler, timeout="5s")
            except (OSError, TimeoutError) as e:
                raise EngineError(f"cannot reach the Dask scheduler at {self.scheduler} ({e})") from None
            self._check_workers()
            return
        # the scheduler always serves HTTP (health, metrics): on a free port, so two sweeps never collide
        self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                     dashboard_address=":0", silence_logs=DASK_LOG_LEVEL)
        self._client = Client(self._cluster)

    def close(self) -> None:
        """Close the client and, when the engine started it, the local cluster (its workers are killed)."""
        client, cluster, self._client, self._cluster = self._client, self._cluster, None, None
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()

    @contextmanager
    def session(self) -> Iterator[Engine]:
        """Yield this engine started: for the block only, unless it was already running."""
        if self._client is not None:
            yield self
            return
        with self:
            yield self

    def split(self, n: int, target: int) -> list[tuple[int, int]]:
        """Return [a, b) slices of n items, about ``target`` each, in a multiple of the worker count of tasks.

        Whole rounds keep every worker busy to the end (25 tasks on 2 workers leave one idle for the last).
        """
        if n <= 0:
            return []
        workers = self.workers if self.scheduler is None else max(1, self.n_workers())
        tasks = max(1, round(n / max(1, target) / workers)) * workers
        size = -(-n // tasks)
        return [(a, min(n, a + size)) for a in range(0, n, size)]

    def n_workers(self) -> int:
        """Return the number of workers the scheduler knows now."""
        return len(self.client.scheduler_info(n_workers=-1)["workers"])

    def _check_workers(self) -> None:
        """Raise EngineError unless every worker imports slip_core with the client's code_version()."""
        if self.n_workers() == 0:
            raise EngineError(f"the Dask scheduler at {self.scheduler} has no workers")
        try:  # Dask's own check: python, dask, distributed, msgpack, cloudpickle... the same everywhere
            self.client.get_versions(check=True)
        except ValueError as e:
            first = next((ln.strip() for ln in str(e).splitlines() if ln.strip()), str(e))
            raise EngineError(f"the cluster at {self.scheduler} runs other library versions than the client "
                              f"({first}); install ros2_ws/requirements.lock on every worker") from None
        mine = code_version()
        try:
            theirs = self.client.run(code_version)
        except Exception as e:  # noqa: BLE001 - a worker without slip_core fails the import
            raise EngineError(f"a worker of {self.scheduler} cannot import slip_core ({type(e).__name__}: {e}); "
                              "install the package on every worker") from None
        bad = {w: v for w, v in theirs.items() if v != mine}
        if bad:
            w, v = next(iter(bad.items()))
            raise EngineError(f"worker {w} runs slip_core {v}, the client {mine}: install the same code on "
                              f"every worker ({len(bad)} of {len(theirs)} differ)")

    def run(self, fn: Callable, tasks: Sequence[tuple], *, context: Any = None, sizes: Sequence[int] | None = None,
            desc: str = "", unit: str = "item", progress: bool = True,
            on_done: Callable[[int, Any], None] | None = None) -> None:
        """Run fn(context, *task) for every task on the cluster; call on_done(index, result) as each finishes.

        The bar advances by sizes[index] (default 1) per finished task, so its rate is in ``unit``/s.
        A task that raises stops the run with its exception.
        """
        from dask.distributed import as_completed

        sizes = list(sizes) if sizes is not None else [1] * len(tasks)
        with self.session():
            ctx = self.client.submit(_identity, context, pure=False)
            # on every worker before the tasks go out: else the scheduler, keen on data locality, queues
            # them all on the one worker that holds the context (a task result: Dask can recompute it)
            self.client.replicate([ctx])
            futures = [self.client.submit(_call, fn, ctx, *t, pure=False) for t in tasks]
            index = {f.key: i for i, f in enumerate(futures)}
            try:
                with progress_bar(total=sum(sizes), desc=desc, unit=unit, enabled=progress) as bar:
                    for f in as_completed(futures):
                        i = index[f.key]
                        r = f.result()
                        f.release()
                        if on_done is not None:
                            on_done(i, r)
                        bar.update(sizes[i])
            finally:
                self.client.cancel(futures + [ctx])


def parallel_map(fn: Callable[[Any], Any], items: Sequence, *, desc: str, unit: str = "item", progress: bool = True,
                 workers: int | None = None, engine: Engine | None = None, initializer: Callable | None = None,
                 initargs: tuple = (), chunksize: int = 1) -> list:
    """Return [fn(item) for item in items], computed on the engine's workers, in the items' order.

    Items go out in tasks of ``chunksize``.  ``initializer(*initargs)`` runs once per worker process
    before its first item (e.g. to build controllers there); it is re-run on a replacement worker.
    """
    engine = engine or Engine(workers=workers)
    batches = [list(items[a:a + chunksize]) for a in range(0, len(items), chunksize)]
    token = hashlib.sha256(repr((getattr(initializer, "__qualname__", None), initargs)).encode()).hexdigest()
    out: list = [None] * len(batches)

    def done(i, rows):
        out[i] = rows

    engine.run(_map_batch, [(fn, b) for b in batches], context=(initializer, tuple(initargs), token),
               sizes=[len(b) for b in batches], desc=desc, unit=unit, progress=progress, on_done=done)
    return [r for rows in out for r in rows]


# ---------------------------------------------------------------------------------------------
# run in the workers

_CACHE: dict = {}


def worker_cached(key: Any, factory: Callable[[], Any]) -> Any:
    """Return factory() built once per worker process for a hashable key (controllers, unpacked models)."""
    if key not in _CACHE:
        _CACHE[key] = factory()
    return _CACHE[key]


def _identity(x: Any) -> Any:
    """Return x (the shared context as a task, so Dask can recompute it on a replacement worker)."""
    return x


def _call(fn: Callable, context: Any, *args: Any) -> Any:
    """Return fn(context, *args) in a worker, Dask's logs quietened."""
    logging.getLogger("distributed").setLevel(DASK_LOG_LEVEL)
    return fn(context, *args)


def _map_batch(context: tuple, fn: Callable, batch: list) -> list:
    """Return [fn(item) for item in batch], running the context's initializer once per worker process."""
    initializer, initargs, token = context
    if initializer is not None:
        worker_cached(("initializer", token), lambda: initializer(*initargs) or True)
    return [fn(item) for item in batch]
