"""The options of ``slip bench``, typed: what a section may be asked to change from its defaults."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class BenchOptions:
    """Options every section receives (``run(*, options)``); each section reads the ones that concern it."""

    ros_steps: int = 1000  # steps per real-time run (ros)
    ros_real_time_factor: float = 1.0  # real_time_factor of those runs (ros)
    ros_runs: tuple[str, ...] = ()  # only these runs: keys or controller names (ros; empty: all)
    ros_sched_trace: bool = False  # trace the scheduler beside each run (ros; tracefs, root)
    startup_runs: int = 5  # node starts per controller (startup)
    startup_baseline: str | None = None  # another source tree to time alternately (startup)
    soak_steps: int = 10_000  # lockstep steps (soak)

    @classmethod
    def from_args(cls, args) -> BenchOptions:
        """Return the options of parsed ``slip bench`` arguments (an option left out keeps its default)."""
        given = {"ros_steps": args.ros_steps, "ros_real_time_factor": args.ros_real_time_factor,
                 "ros_runs": tuple(args.ros_runs.split(",")) if args.ros_runs else None,
                 "ros_sched_trace": getattr(args, "ros_sched_trace", None),
                 "startup_runs": args.startup_runs, "startup_baseline": args.startup_baseline,
                 "soak_steps": args.soak_steps}
        return cls(**{k: v for k, v in given.items() if v is not None})
