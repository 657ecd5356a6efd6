"""Benchmarks behind ``slip bench``: percentiles of repeated timings, baselines in the same run.

One module per section; the registry below is the one place that lists them. Every section is
``run(*, options: BenchOptions) -> dict``; the sections that start ROS 2 processes (minutes) run only
when asked for by name.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from . import controller, deadbeat3d, machine, recording, ros, soak, startup, step, surrogate, sweep
from .formatting import format_section
from .options import BenchOptions


@dataclass(frozen=True)
class Section:
    """One bench section: its name, what it times, whether it starts ROS 2 processes, and how to run it."""

    name: str
    description: str
    starts_ros: bool
    run: Callable[..., dict]  # run(*, options: BenchOptions) -> dict


#: Every section of ``slip bench``, in the order they run by default.
SECTIONS: dict[str, Section] = {s.name: s for s in (
    Section("step", "one exact step, the 1080-point dataset, the solve_ivp baseline", False, step.run),
    Section("surrogate", "prediction time of each surrogate", False, surrogate.run),
    Section("controller", "every controller's solve, with same-run baselines", False, controller.run),
    Section("deadbeat3d", "the 3D law, controller and Newton continuation", False, deadbeat3d.run),
    Section("machine", "the machine's real-time floor without ROS", False, machine.run),
    Section("sweep", "the sweep engine's throughput and scaling", False, sweep.run),
    Section("ros", "real-time runs over ROS 2 against the transport floor", True, ros.run),
    Section("recording", "the recorder's effect on latency", True, recording.run),
    Section("startup", "the controller node's time to ready and import closure", True, startup.run),
    Section("soak", "a long recorded run: memory, CPU and bag bytes per step", True, soak.run),
)}


def run_sections(names: list[str], options: BenchOptions, log: Callable[[str], None] | None = None) -> dict:
    """Return {section: its results} of the named sections, run in order (ValueError naming unknown ones)."""
    unknown = [n for n in names if n not in SECTIONS]
    if unknown:
        raise ValueError(f"unknown bench section(s) {unknown}; known: {sorted(SECTIONS)}")
    out = {}
    for n in names:
        if log is not None:
            log(f"running {n} ...")
        out[n] = SECTIONS[n].run(options=options)
    return out


__all__ = ["SECTIONS", "BenchOptions", "Section", "format_section", "run_sections"]
