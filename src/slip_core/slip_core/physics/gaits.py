"""Fixed points, linearisation and the 3D reference gait of the exact step map."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import brentq, least_squares

from .failures import Failure
from .maps import _as_control, expand_controls, step
from .params import PAPER_THETA0, SPRINTER_3D, SlipParams

#: Central-difference step for linearisation (Bhounsule et al., sec. 5).
FD_STEP = 1e-4


@dataclass(frozen=True)
class FixedPoint2D:
    """A 2D period-one gait: apex (vx m/s, z m) mapped to itself by touchdown angle theta (rad)."""

    vx: float
    z: float
    touchdown_angle: float
    fixed: str  # which coordinate was held ("z" or "vx"): the family is one-parameter
    residual: float  # |F(x0, u0) - x0|, 2-norm
    time_to_touchdown: float  # s, apex to touchdown at the fixed point

    @property
    def state(self) -> np.ndarray:
        """Return (vx, z)."""
        return np.array([self.vx, self.z])

    def to_dict(self) -> dict:
        """Return a JSON-able dict."""
        return asdict(self)


def _residual_vx(vx: float, z: float, theta: float, params: SlipParams) -> float:
    r = step((vx, z), theta, params)
    if not r.success:
        return math.nan
    return float(r.apex[1] - vx)


def _bracket_root(fun, grid: np.ndarray) -> tuple[float, float]:
    vals = [fun(v) for v in grid]
    for a, b, fa, fb in zip(grid[:-1], grid[1:], vals[:-1], vals[1:]):
        if math.isfinite(fa) and math.isfinite(fb) and fa * fb <= 0:
            return float(a), float(b)
    raise ValueError("no fixed point found in the searched range")


def fixed_point_2d(
    params: SlipParams,
    touchdown_angle: float = PAPER_THETA0,
    z: float | None = 1.038,
    vx: float | None = None,
) -> FixedPoint2D:
    """Return the 2D fixed point for the angle, holding apex height z (m) or speed vx (m/s).

    Energy is conserved, so period-one gaits form a one-parameter family at each angle; one
    coordinate must be held and the other is solved for (brentq, to 1e-13).
    """
    theta = float(touchdown_angle)
    if (z is None) == (vx is None):
        raise ValueError("hold exactly one of z or vx")
    if z is not None:
        fun = lambda v: _residual_vx(v, z, theta, params)  # noqa: E731
        a, b = _bracket_root(fun, np.linspace(0.05, 15.0, 300))
        v0 = brentq(fun, a, b, xtol=1e-14, rtol=1e-14)
        z0, fixed = float(z), "z"
    else:
        fun = lambda zz: _residual_vx(vx, zz, theta, params)  # noqa: E731
        lo = params.leg_length * max(math.cos(theta), params.min_apex_height_ratio) + 1e-9
        a, b = _bracket_root(fun, np.linspace(lo, lo + 2.0 * params.leg_length, 400))
        z0 = brentq(fun, a, b, xtol=1e-14, rtol=1e-14)
        v0, fixed = float(vx), "vx"
    r = step((v0, z0), theta, params)
    res = float(np.linalg.norm(r.apex_2d - np.array([v0, z0])))
    return FixedPoint2D(float(v0), float(z0), theta, fixed, res, r.t_touchdown)


@dataclass(frozen=True)
class Linearization:
    """x_{i+1} - x0 ~ A (x_i - x0) + B (u_i - u0) at a fixed point."""

    A: np.ndarray
    B: np.ndarray
    x0: np.ndarray
    u0: np.ndarray
    control_names: tuple[str, ...]

    @property
    def eigenvalues(self) -> np.ndarray:
        """Return the eigenvalues of A sorted by magnitude."""
        ev = np.linalg.eigvals(self.A)
        return ev[np.argsort(np.abs(ev))]

    def to_dict(self) -> dict:
        """Return a JSON-able dict."""
        ev = self.eigenvalues
        return {
            "A": self.A.tolist(),
            "B": self.B.tolist(),
            "x0": self.x0.tolist(),
            "u0": self.u0.tolist(),
            "controls": list(self.control_names),
            "eigenvalues": [float(e.real) if abs(e.imag) < 1e-12 else [e.real, e.imag] for e in ev],
        }


def map_2d(x: np.ndarray, u: np.ndarray, names: tuple[str, ...], params: SlipParams) -> np.ndarray:
    """Return F(x, u) for the 2D state (vx, z) and the named controls; raises if the step fails."""
    full = expand_controls(np.asarray(u, dtype=float)[None, :], names, params)[0]
    r = step(np.asarray(x, dtype=float), _as_control(tuple(full), params), params)
    if not r.success:
        raise ValueError(f"step failed at x={list(x)}, u={list(u)}: {r.failure.detail}")
    return r.apex_2d


def linearize_2d(
    params: SlipParams,
    x0: np.ndarray,
    u0: np.ndarray,
    names: tuple[str, ...] = ("touchdown_angle",),
    h: float = FD_STEP,
) -> Linearization:
    """Return A = dF/dx and B = dF/du by central differences with step h."""
    x0 = np.asarray(x0, dtype=float)
    u0 = np.asarray(u0, dtype=float)
    A = np.empty((2, 2))
    B = np.empty((2, len(u0)))
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        A[:, j] = (map_2d(x0 + e, u0, names, params) - map_2d(x0 - e, u0, names, params)) / (2 * h)
    for j in range(len(u0)):
        e = np.zeros(len(u0))
        # a stiffness control is in N/m: scale the step so that it is relative
        hj = h * max(1.0, abs(u0[j])) if names[j].startswith("stiffness") else h
        e[j] = hj
        B[:, j] = (map_2d(x0, u0 + e, names, params) - map_2d(x0, u0 - e, names, params)) / (2 * hj)
    return Linearization(A, B, x0, u0, tuple(names))


@dataclass(frozen=True)
class ReferenceGait3D:
    """Neutral (straight, period-one) 3D gait fitted to gait measurements."""

    touchdown_angle: float  # rad
    stiffness: float  # N/m
    apex_height: float  # m
    apex_speed: float  # m/s
    contact_time: float  # s
    flight_time: float  # s
    mean_contact_speed: float  # m/s, horizontal distance in stance / contact time
    step_length: float  # m, apex-to-apex distance
    params: SlipParams
    residual: float

    def state(self) -> np.ndarray:
        """Return the reference apex (x, vx, y, vy, z) with x = y = 0."""
        return np.array([0.0, self.apex_speed, 0.0, 0.0, self.apex_height])

    def control(self) -> tuple[float, float, float, float]:
        """Return the reference control (theta, phi, k_c, k_d)."""
        return (self.touchdown_angle, 0.0, self.stiffness, self.stiffness)

    def to_dict(self) -> dict:
        """Return a JSON-able dict."""
        d = asdict(self)
        d["params"] = self.params.to_dict()
        d["touchdown_angle_deg"] = math.degrees(self.touchdown_angle)
        return d


def gait_measures(state, control, params: SlipParams) -> tuple[float, float, float, float]:
    """Return (contact time s, flight time s, mean contact speed m/s, vx residual) of one step."""
    r = step(state, control, params)
    if not r.success:
        return (math.nan,) * 4
    contact = r.t_liftoff - r.t_touchdown
    # flight: lift-off to the next touchdown at the same angle (symmetric gait)
    theta = control[0]
    drop = r.apex[4] - params.leg_length * math.cos(theta)
    flight = (r.t_apex - r.t_liftoff) + math.sqrt(max(drop, 0.0) * 2.0 / params.gravity)
    td_x = state[0] + state[1] * r.t_touchdown
    lo_x = r.apex[0] - r.apex[1] * (r.t_apex - r.t_liftoff)
    speed = (lo_x - td_x) / contact
    return contact, flight, speed, float(r.apex[1] - state[1])


def fit_sprinter_gait(
    mass: float = 72.7,
    leg_length: float = 0.97,
    contact_time: float = 0.110,
    flight_time: float = 0.141,
    contact_speed: float = 8.1,
    gravity: float = 9.81,
) -> ReferenceGait3D:
    """Return the neutral gait (theta*, k*, apex height, apex speed) matching the measurements.

    Unknowns (theta, k, vx); the apex height follows from the flight time of a symmetric gait,
    z = l cos(theta) + g (t_f / 2)^2 / 2. Solved by least squares to ~1e-12.
    """

    def resid(p):
        theta, k, vx = p
        prm = SlipParams(mass=mass, leg_length=leg_length, stiffness=k, gravity=gravity, min_apex_height_ratio=0.0)
        z = leg_length * math.cos(theta) + 0.5 * gravity * (flight_time / 2) ** 2
        c, f, s, dv = gait_measures((0.0, vx, 0.0, 0.0, z), (theta, 0.0, k, k), prm)
        if not math.isfinite(c):
            return [1e3, 1e3, 1e3]
        return [(c - contact_time) / contact_time, (s - contact_speed) / contact_speed, dv / contact_speed]

    theta_guess = math.asin(min(0.9, contact_speed * contact_time / (2 * leg_length)))  # contact length / 2
    sol = least_squares(resid, x0=[theta_guess, 20_000.0, contact_speed], x_scale=[0.1, 5_000.0, 1.0],
                        xtol=1e-15, ftol=1e-15, gtol=1e-15)
    theta, k, vx = sol.x
    prm = SlipParams(mass=mass, leg_length=leg_length, stiffness=float(k), gravity=gravity, min_apex_height_ratio=0.0)
    z = leg_length * math.cos(theta) + 0.5 * gravity * (flight_time / 2) ** 2
    c, f, s, _ = gait_measures((0.0, vx, 0.0, 0.0, z), (theta, 0.0, k, k), prm)
    r = step((0.0, vx, 0.0, 0.0, z), (theta, 0.0, k, k), prm)
    if r.failure != Failure.NONE:
        raise ValueError(f"sprinter gait fit failed: {r.failure.detail}")
    return ReferenceGait3D(float(theta), float(k), float(z), float(vx), c, f, s, float(r.apex[0]), prm,
                           float(np.linalg.norm(sol.fun)))


__all__ = ["FixedPoint2D", "Linearization", "ReferenceGait3D", "fixed_point_2d", "linearize_2d",
           "fit_sprinter_gait", "gait_measures", "map_2d", "SPRINTER_3D"]
