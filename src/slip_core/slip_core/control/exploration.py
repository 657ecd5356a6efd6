"""Exploration for identification: seeded zero-mean dither on the published commands (persistent excitation).

A bag of a closed-loop run at the fixed point holds one control per state and no information about
the map around it; a surrogate fitted to such a bag is blind.  :class:`Exploration` adds
``N(0, angle_sigma)`` to the touchdown angle and relative ``N(0, stiffness_sigma)`` to the
decompression stiffness of every command, drawn from (seed, step) only, so a run and its offline
re-run dither alike.  The dithered command is what the simulator applies and what the bag records.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..physics.params import ControlBounds
from .command import Command


@dataclass(frozen=True)
class Exploration:
    """Dither on the commands: sigma of the touchdown angle (rad) and relative sigma of k_d; a seed."""

    angle_sigma: float = 0.0
    stiffness_sigma: float = 0.0
    seed: int = 0
    bounds: ControlBounds = ControlBounds()

    def __post_init__(self) -> None:
        if not (0.0 <= self.angle_sigma <= 0.2 and 0.0 <= self.stiffness_sigma <= 0.5):
            raise ValueError(f"exploration sigmas out of range: angle {self.angle_sigma!r} (0..0.2 rad), "
                             f"stiffness {self.stiffness_sigma!r} (0..0.5)")

    @property
    def off(self) -> bool:
        """Return True when no dither is added."""
        return self.angle_sigma == 0.0 and self.stiffness_sigma == 0.0

    def apply(self, cmd: Command, step: int) -> Command:
        """Return the command of step ``step`` with its dither (clipped into the control bounds)."""
        if self.off:
            return cmd
        n = np.random.default_rng([self.seed, int(step), 3]).normal(0.0, 1.0, 2)
        lo, hi = self.bounds.touchdown_angle
        th = float(np.clip(cmd.touchdown_angle + self.angle_sigma * n[0], lo, hi))
        klo, khi = self.bounds.stiffness_decompression
        kd = float(np.clip(cmd.stiffness_decompression * (1.0 + self.stiffness_sigma * n[1]), klo, khi))
        return replace(cmd, touchdown_angle=th, stiffness_decompression=kd,
                       reason=(cmd.reason + "; " if cmd.reason else "") + "explored")
