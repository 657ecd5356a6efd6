"""A sweep's results on disk: a Zarr store with one chunk per task, resumable.

Layout: one group per part of the sweep (a controller, a branch of a law), each holding 1-D or N-D arrays
chunked along the first axis exactly as the tasks cut the states, and a ``done`` array (one bool per
task) written after the task's data.  The root's attributes hold the sweep's spec: its parameters,
the code version and the model hashes.  Opening an existing store to resume requires the same spec,
so a resumed sweep never mixes results of different runs.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: Format of a sweep store's root attributes.
STORE_FORMAT = "slip-sweep/1"


class StoreError(ValueError):
    """A sweep store that cannot be opened, or that belongs to another sweep."""


@dataclass(frozen=True)
class ArraySpec:
    """One result array per part: its name, the shape of one state's value, dtype and fill value."""

    name: str
    dtype: str
    fill: float | int | bool
    inner: tuple[int, ...] = ()


class SweepStore:
    """The Zarr store of one sweep: parts x arrays over n_states, chunked by ``chunk`` states per task."""

    def __init__(self, group, spec: dict) -> None:
        self.group, self.spec = group, spec
        self.n_states = int(spec["n_states"])
        self.chunk = int(spec["chunk"])

    @property
    def n_chunks(self) -> int:
        """Return the number of tasks per part (ceil(n_states / chunk))."""
        return math.ceil(self.n_states / self.chunk)

    def bounds(self, i: int) -> tuple[int, int]:
        """Return the state slice [a, b) of task i."""
        return i * self.chunk, min(self.n_states, (i + 1) * self.chunk)

    @classmethod
    def open(cls, path: str, spec: dict, parts: Sequence[str], arrays: Sequence[ArraySpec],
             resume: bool = False) -> SweepStore:
        """Return the store at path: created afresh, or (resume) reopened if its spec equals this one."""
        import zarr

        spec = {"format": STORE_FORMAT, **json.loads(json.dumps(spec))}  # plain JSON types, as stored
        if resume and os.path.exists(path):
            try:
                g = zarr.open_group(path, mode="r+")
                old = dict(g.attrs).get("spec")
            except Exception as e:  # noqa: BLE001 - any failure to read is a bad store
                raise StoreError(f"{path}: not a sweep store ({type(e).__name__}: {e})") from None
            if old != spec:
                diff = sorted(k for k in set(spec) | set(old or {}) if (old or {}).get(k) != spec.get(k))
                raise StoreError(f"{path}: belongs to another sweep (differs in {', '.join(diff)}); "
                                 "use another --out or drop --resume")
            return cls(g, spec)
        if os.path.exists(path) and not resume:
            if not os.path.isdir(path) or os.listdir(path) and not os.path.exists(os.path.join(path, "zarr.json")):
                raise StoreError(f"{path}: exists and is not a sweep store; refusing to overwrite it")
        g = zarr.open_group(path, mode="w")
        store = cls(g, spec)
        for part in parts:
            store.add_part(part, arrays)
        g.attrs["spec"] = spec
        return store

    def add_part(self, part: str, arrays: Sequence[ArraySpec]) -> None:
        """Add a part (a branch found during the sweep) with its arrays, all at their fill values."""
        pg = self.group.create_group(part)
        for a in arrays:
            pg.create_array(a.name, shape=(self.n_states, *a.inner), chunks=(self.chunk, *a.inner), dtype=a.dtype,
                            fill_value=a.fill)
        pg.create_array("done", shape=(self.n_chunks,), chunks=(1,), dtype="bool", fill_value=False)

    @classmethod
    def read(cls, path: str) -> SweepStore:
        """Return an existing store opened read-only (StoreError if it is not a sweep store)."""
        import zarr

        try:
            g = zarr.open_group(path, mode="r")
            spec = dict(g.attrs)["spec"]
        except Exception as e:  # noqa: BLE001
            raise StoreError(f"{path}: not a sweep store ({type(e).__name__}: {e})") from None
        if not isinstance(spec, dict) or spec.get("format") != STORE_FORMAT:
            raise StoreError(f"{path}: not a {STORE_FORMAT} store")
        return cls(g, spec)

    def missing(self, part: str) -> list[int]:
        """Return the task indices of a part whose results are not in the store yet."""
        return [int(i) for i in np.flatnonzero(~self.group[part]["done"][:])]

    def write(self, part: str, i: int, values: dict[str, np.ndarray]) -> None:
        """Write task i's arrays of a part, then mark it done (a kill in between only loses this task)."""
        a, b = self.bounds(i)
        pg = self.group[part]
        for name, v in values.items():
            pg[name][a:b] = v
        pg["done"][i] = True

    def array(self, part: str, name: str) -> np.ndarray:
        """Return a whole result array of a part."""
        return self.group[part][name][:]

    def complete(self) -> bool:
        """Return True when every task of every part is done."""
        return all(bool(np.all(self.group[p]["done"][:])) for p in self.parts())

    def parts(self) -> list[str]:
        """Return the parts (groups) of the store, sorted."""
        return sorted(name for name, _ in self.group.groups())
