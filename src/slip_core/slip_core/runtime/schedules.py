"""Text schedules given as node parameters: perturbations and reference-lane changes by step."""

from __future__ import annotations

import math

import numpy as np


def parse_perturb_schedule(text: str) -> dict[int, np.ndarray]:
    """Return {step: perturbation} from 'step:dvx:dz[,...]' (2D) or 'step:dx:dvx:dy:dvy:dz' (3D); m, m/s."""
    out: dict[int, np.ndarray] = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        try:
            parts = [float(v) for v in item.split(":")]
        except ValueError:
            parts = []
        if len(parts) not in (3, 6) or not all(math.isfinite(v) for v in parts) or parts[0] < 0 \
                or parts[0] != int(parts[0]):
            raise ValueError(f"perturb_schedule item {item!r}: expected step:dvx:dz or step:dx:dvx:dy:dvy:dz "
                             "(a step >= 0 and finite numbers)")
        out[int(parts[0])] = np.array(parts[1:])
    return out


def parse_lane_schedule(text: str) -> dict[int, float]:
    """Return {step: lane y (m)} from 'step:y[,step:y]'."""
    out: dict[int, float] = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        try:
            a, b = item.split(":")
            step, y = int(a), float(b)
        except ValueError:
            raise ValueError(f"lane_change item {item!r}: expected step:y") from None
        if step < 0 or not math.isfinite(y):
            raise ValueError(f"lane_change item {item!r}: expected a step >= 0 and a finite y (m)")
        out[step] = y
    return out
