"""Switching the controller while the stack runs: build and warm the new one off the hot path, swap at an apex.

``ControllerSwitch.request`` starts building the named controller on a background thread (loading and
verifying its models, one warm-up solve so numba and the caches are hot); the node keeps answering with
the current controller meanwhile.  At each apex the node calls ``take``: it returns the new controller
once it is ready, exactly once, so the swap happens at a step boundary and no step goes unanswered.
A build that fails is reported by ``take`` as an error and the current controller stays.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from ..control.command import Controller
from ..control.factory import warm_up
from .realtime import take_node_cpus


@dataclass
class Switch:
    """The outcome of one request: the new controller (or the error), ready to swap in."""

    name: str
    controller: Controller | None = None
    error: str = ""
    build_seconds: float = math.nan


@dataclass
class ControllerSwitch:
    """One pending controller switch at a time; the latest request wins."""

    build: Callable[[str], Controller]  # name -> controller (loads and verifies its models)
    model: str = "2d"  # which warm-up apexes (control.factory.WARM_STATES) the new controller solves
    clock: Callable[[], float] = time.perf_counter

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._ready: Switch | None = None
        self._generation = 0
        self.requested: str | None = None

    def request(self, name: str, background: bool = True) -> None:
        """Start building controller ``name`` (on a thread unless background is False)."""
        with self._lock:
            self._generation += 1
            gen = self._generation
            self._ready = None
            self.requested = name

        def work() -> None:
            t0 = self.clock()
            try:
                ctl = self.build(name)
                warm_up(ctl, self.model)  # compile, fill the caches
                out = Switch(name, ctl, build_seconds=self.clock() - t0)
            except Exception as e:  # noqa: BLE001 - any build failure is reported, the current controller stays
                out = Switch(name, error=f"{type(e).__name__}: {e}", build_seconds=self.clock() - t0)
            with self._lock:
                if gen == self._generation:  # a newer request supersedes this one
                    self._ready = out

        if background:
            def build_in_background() -> None:
                take_node_cpus()  # not the one CPU a pinned main thread (its starter) has
                work()

            threading.Thread(target=build_in_background, name=f"build-{name}", daemon=True).start()
        else:
            work()

    def take(self) -> Switch | None:
        """Return the finished switch once (call at a step boundary), else None while building or idle."""
        with self._lock:
            out, self._ready = self._ready, None
            if out is not None:
                self.requested = None
        return out
