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


@dataclass(frozen=True, kw_only=True)
class Section:
    """One bench section: its name, what it times, whether it starts ROS 2 processes, and how to run it."""

    name: str
    description: str
    starts_ros: bool
    run: Callable[..., dict]  # run(*, options: BenchOptions) -> dict


#: Every section of ``slip bench``, in the order they run by default.
SECTIONS: dict[str, Section] = {s.name: s for s in (
    Section(name="step", starts_ros=False, run=step.run,
            description="one exact step, the 1080-point dataset, the solve_ivp baseline"),
    Section(name="surrogate", starts_ros=False, run=surrogate.run,
            description="prediction time of each surrogate"),
    Section(name="controller", starts_ros=False, run=controller.run,
            description="every controller's solve, with same-run baselines"),
    Section(name="deadbeat3d", starts_ros=False, run=deadbeat3d.run,
            description="the 3D law, controller and Newton continuation"),
    Section(name="machine", starts_ros=False, run=machine.run,
            description="the machine's real-time floor without ROS"),
    Section(name="sweep", starts_ros=False, run=sweep.run,
            description="the sweep engine's throughput and scaling"),
    Section(name="ros", starts_ros=True, run=ros.run,
            description="real-time runs over ROS 2 against the transport floor"),
    Section(name="recording", starts_ros=True, run=recording.run,
            description="the recorder's effect on latency"),
    Section(name="startup", starts_ros=True, run=startup.run,
            description="the controller node's time to ready and import closure"),
    Section(name="soak", starts_ros=True, run=soak.run,
            description="a long recorded run: memory, CPU and bag bytes per step"),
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
