"""Physical parameters, controls and bounds of the SLIP hopper: the one typed place for them."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np


@dataclass(frozen=True)
class SlipParams:
    """Physical parameters of the point-mass spring-leg hopper (SI units)."""

    mass: float = 100.0  # kg
    leg_length: float = 1.0  # m, spring rest length l0
    stiffness: float = 10_000.0  # N/m, nominal k (k_c = k_d = k unless commanded)
    gravity: float = 9.81  # m/s^2
    min_apex_height_ratio: float = 0.95  # apex below this * l0 is a failure (paper, sec. 4.4)
    collapse_ratio: float = 0.05  # leg shorter than this * l0 counts as collapsed
    damping: float = 0.0  # N s/m, viscous leg damping in stance (0: the papers' lossless spring)

    def __post_init__(self) -> None:
        for name in ("mass", "leg_length", "stiffness", "gravity"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"SlipParams.{name} must be a positive finite number, got {v!r}")
        if not (0.0 <= self.collapse_ratio < 1.0):
            raise ValueError(f"SlipParams.collapse_ratio must be in [0, 1), got {self.collapse_ratio!r}")
        if not (isinstance(self.damping, (int, float)) and math.isfinite(self.damping) and self.damping >= 0):
            raise ValueError(f"SlipParams.damping must be a finite number >= 0, got {self.damping!r}")

    def to_dict(self) -> dict:
        """Return the parameters as a plain JSON-able dict (damping only when non-zero, as files before it)."""
        d = asdict(self)
        if d["damping"] == 0.0:
            del d["damping"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SlipParams:
        """Return parameters from a dict written by :meth:`to_dict` (unknown keys are an error)."""
        known = set(cls.__dataclass_fields__)
        extra = set(d) - known
        if extra:
            raise ValueError(f"unknown SlipParams fields: {sorted(extra)}")
        return cls(**d)

    def matches(self, other: SlipParams, rtol: float = 1e-12) -> bool:
        """Return True when every field equals the other's to relative tolerance rtol."""
        a, b = asdict(self), asdict(other)
        return all(math.isclose(a[k], b[k], rel_tol=rtol, abs_tol=0.0) for k in a)

    def with_(self, **changes: float) -> SlipParams:
        """Return a copy with the given fields changed."""
        return replace(self, **changes)


#: Bhounsule et al., sec. 4.4: m = 100 kg, l0 = 1 m, k = 10 kN/m, g = 9.81.
PAPER_2D = SlipParams()

#: Carver et al.'s human sprinter (m = 72.7 kg, l = 0.97 m); the stiffness is fitted by
#: :func:`slip_core.physics.gaits.fit_sprinter_gait` (18 773 N/m); Carver et al. have no apex-height
#: clearance rule, only l cos(theta) < apex height, so min_apex_height_ratio is 0.
SPRINTER_3D = SlipParams(mass=72.7, leg_length=0.97, stiffness=18_773.0, min_apex_height_ratio=0.0)


@dataclass(frozen=True)
class Control:
    """Per-step control: touchdown angles (rad) and compression/decompression stiffness (N/m)."""

    touchdown_angle: float
    azimuth: float = 0.0
    stiffness_compression: float | None = None  # None = params.stiffness
    stiffness_decompression: float | None = None  # None = params.stiffness

    def resolved(self, params: SlipParams) -> tuple[float, float, float, float]:
        """Return (theta, phi, k_c, k_d) with defaults filled from params."""
        kc = params.stiffness if self.stiffness_compression is None else self.stiffness_compression
        kd = params.stiffness if self.stiffness_decompression is None else self.stiffness_decompression
        return float(self.touchdown_angle), float(self.azimuth), float(kc), float(kd)


@dataclass(frozen=True)
class ControlBounds:
    """Box bounds on the controls, as used by the optimisers and the trainer (rad, N/m)."""

    touchdown_angle: tuple[float, float] = (math.radians(5.0), math.radians(60.0))
    azimuth: tuple[float, float] = (-math.radians(30.0), math.radians(30.0))
    stiffness_compression: tuple[float, float] = (5_000.0, 20_000.0)
    stiffness_decompression: tuple[float, float] = (5_000.0, 20_000.0)

    def for_names(self, names: tuple[str, ...]) -> np.ndarray:
        """Return an (n, 2) array of [low, high] for the named controls."""
        return np.array([getattr(self, n) for n in names], dtype=float)


@dataclass(frozen=True)
class RegulatorWeights:
    """Quadratic cost weights of the one-step regulators (Bhounsule et al., sec. 5)."""

    state: tuple[float, ...] = (1.0, 100.0)  # Q diagonal for (vx, z)
    control: tuple[float, ...] = (0.1,)  # R diagonal, one per control (the last one repeats)


#: Paper's fixed-point touchdown angle, 20 degrees (rad).
PAPER_THETA0 = math.radians(20.0)

#: Bhounsule et al., sec. 5: the grid of apex states (vx 0.5..5 m/s by 0.5, z 0.95..1.15 m by 0.025)
#: of the training data and of the 90 initial conditions of the evaluation.
PAPER_VX = np.round(np.arange(0.5, 5.0001, 0.5), 10)
PAPER_Z = np.round(np.arange(0.95, 1.15001, 0.025), 10)

#: Largest apex speed component |vx|, |vy| a step accepts (m/s): 20x the 2D gait's and 6x the sprinter's.
#: Beyond it a step is physically meaningless and numerically unbounded (the stance integration runs for
#: minutes), so it is refused with this bound named instead of being attempted.
MAX_APEX_SPEED = 50.0
#: Highest apex a step accepts, in leg lengths (z <= MAX_APEX_HEIGHT_RATIO * l0).
MAX_APEX_HEIGHT_RATIO = 50.0
