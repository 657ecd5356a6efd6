"""The exact apex-to-apex step map F(x, u) of the SLIP: single, batch and with trajectory.

States: 3D apex (x, vx, y, vy, z); the paper's 2D state is (vx, z) with x = y = vy = 0.
Controls: (touchdown_angle, azimuth, stiffness_compression, stiffness_decompression);
the 2D model uses azimuth 0 and, unless commanded, k_c = k_d = params.stiffness.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from . import dynamics as dyn
from .failures import Failure
from .params import MAX_APEX_HEIGHT_RATIO, MAX_APEX_SPEED, Control, SlipParams

STATE_2D = ("vx", "z")
STATE_3D = ("x", "vx", "y", "vy", "z")
CONTROL_NAMES = ("touchdown_angle", "azimuth", "stiffness_compression", "stiffness_decompression")
_IDX_2D = [1, 4]


@dataclass(frozen=True)
class StepResult:
    """Outcome of one step: the failure (NONE on success), next apex and event times (s)."""

    failure: Failure
    apex: np.ndarray  # next apex (x, vx, y, vy, z), NaN where not reached
    t_touchdown: float
    t_bottom: float
    t_liftoff: float
    t_apex: float
    foot: tuple[float, float]
    min_leg_length: float

    @property
    def success(self) -> bool:
        """Return True when the step reached a valid next apex."""
        return self.failure == Failure.NONE

    @property
    def apex_2d(self) -> np.ndarray:
        """Return the next apex as the 2D state (vx, z)."""
        return self.apex[_IDX_2D]

    def to_dict(self) -> dict:
        """Return a JSON-able dict with message-style field names."""
        x, vx, y, vy, z = (None if not math.isfinite(v) else float(v) for v in self.apex)
        f = (lambda v: None if not math.isfinite(v) else float(v))
        return {
            "success": self.success,
            "failure": self.failure.name,
            "failure_code": int(self.failure),
            "failure_detail": self.failure.detail,
            "next_apex": {"x": x, "vx": vx, "y": y, "vy": vy, "z": z},
            "events": {
                "touchdown": f(self.t_touchdown),
                "bottom": f(self.t_bottom),
                "liftoff": f(self.t_liftoff),
                "apex": f(self.t_apex),
            },
            "foot": {"x": f(self.foot[0]), "y": f(self.foot[1])},
            "min_leg_length": f(self.min_leg_length),
        }


def validate_inputs(state: np.ndarray, control: tuple[float, float, float, float], params: SlipParams) -> None:
    """Raise ValueError with a one-line reason when a state or control is not admissible."""
    if not isinstance(params, SlipParams):
        raise ValueError("params must be a SlipParams")
    s = np.asarray(state, dtype=float)
    if not np.all(np.isfinite(s)):
        raise ValueError(f"apex state must be finite, got {s.tolist()}")
    theta, phi, kc, kd = control
    for name, v in zip(CONTROL_NAMES, control):
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v!r}")
    if not (-math.pi / 2 < theta < math.pi / 2):
        raise ValueError(f"touchdown_angle must lie in (-pi/2, pi/2) rad, got {theta!r}")
    if kc <= 0 or kd <= 0:
        raise ValueError(f"stiffness must be positive, got k_c={kc!r}, k_d={kd!r} N/m")
    if s[-1] <= 0:
        raise ValueError(f"apex height z must be positive, got {float(s[-1])!r} m")
    z_max = MAX_APEX_HEIGHT_RATIO * params.leg_length
    if s[-1] > z_max:
        raise ValueError(f"apex height z must be at most {z_max:g} m ({MAX_APEX_HEIGHT_RATIO:g} leg lengths), "
                         f"got {float(s[-1])!r} m")
    if max(abs(float(s[1])), abs(float(s[3]))) > MAX_APEX_SPEED:
        raise ValueError(f"apex speed must be at most {MAX_APEX_SPEED:g} m/s per component, got {s.tolist()}")


def _as_state3d(state) -> np.ndarray:
    s = np.asarray(state, dtype=float).reshape(-1)
    if s.size == 2:
        return np.array([0.0, s[0], 0.0, 0.0, s[1]])
    if s.size == 5:
        return s
    raise ValueError(f"apex state must have 2 (vx, z) or 5 (x, vx, y, vy, z) entries, got {s.size}")


def _as_control(control, params: SlipParams) -> tuple[float, float, float, float]:
    if isinstance(control, Control):
        return control.resolved(params)
    if isinstance(control, (int, float)):
        return float(control), 0.0, params.stiffness, params.stiffness
    c = [float(v) for v in control]
    if len(c) == 1:
        return c[0], 0.0, params.stiffness, params.stiffness
    if len(c) == 4:
        return c[0], c[1], c[2], c[3]
    raise ValueError(f"control must be theta or (theta, phi, k_c, k_d), got {len(c)} values")


def _result(code: int, out: np.ndarray) -> StepResult:
    return StepResult(
        failure=Failure(int(code)),
        apex=out[0:5].copy(),
        t_touchdown=float(out[dyn.OUT_T_TOUCHDOWN]),
        t_bottom=float(out[dyn.OUT_T_BOTTOM]),
        t_liftoff=float(out[dyn.OUT_T_LIFTOFF]),
        t_apex=float(out[dyn.OUT_T_APEX]),
        foot=(float(out[dyn.OUT_FOOT_X]), float(out[dyn.OUT_FOOT_Y])),
        min_leg_length=float(out[dyn.OUT_MIN_LEG]),
    )


_NO_REC = np.empty((0, 7))
_NON_FINITE = int(Failure.NON_FINITE)  # a plain int: numpy compares an IntEnum as a Python object, 4x slower


def _kernel_args(params: SlipParams) -> tuple[float, float, float, float, float, float]:
    """Return the kernels' physics arguments: mass (kg), leg length (m), gravity (m/s^2), damping (N s/m), the
    lowest admissible apex (m) and the leg's collapse ratio."""
    return (params.mass, params.leg_length, params.gravity, params.damping,
            params.min_apex_height_ratio * params.leg_length, params.collapse_ratio)


def step(state, control, params: SlipParams) -> StepResult:
    """Return the outcome of one exact apex-to-apex step; raises ValueError for bad input.

    ``state`` is (vx, z) or (x, vx, y, vy, z); ``control`` is theta (rad), a Control, or
    (theta, phi, k_c, k_d).
    """
    s = _as_state3d(state)
    c = _as_control(control, params)
    validate_inputs(s, c, params)
    out = np.empty(dyn.N_OUT)
    code = dyn.step_kernel(
        s[0], s[1], s[2], s[3], s[4], c[0], c[1], c[2], c[3], *_kernel_args(params), out, _NO_REC,
    )
    return _result(code, out)


@dataclass(frozen=True)
class BatchResult:
    """Outcomes of many steps: failure codes (N,), next apexes (N, 5) and event times (N, 4)."""

    codes: np.ndarray
    apex: np.ndarray
    times: np.ndarray  # touchdown, bottom, lift-off, apex (s)

    @property
    def success(self) -> np.ndarray:
        """Return a boolean mask of successful steps."""
        return self.codes == 0

    @property
    def apex_2d(self) -> np.ndarray:
        """Return next apexes as 2D states (N, 2) = (vx, z)."""
        return self.apex[:, _IDX_2D]


def expand_controls(controls: np.ndarray, names: tuple[str, ...], params: SlipParams) -> np.ndarray:
    """Return (N, 4) full controls from (N, len(names)) columns named in CONTROL_NAMES."""
    c = np.atleast_2d(np.asarray(controls, dtype=float))
    if c.shape[1] != len(names):
        raise ValueError(f"controls have {c.shape[1]} columns but {len(names)} names {names}")
    full = np.empty((c.shape[0], 4))
    full[:, 0] = 0.0
    full[:, 1] = 0.0
    full[:, 2] = params.stiffness
    full[:, 3] = params.stiffness
    for j, n in enumerate(names):
        full[:, CONTROL_NAMES.index(n)] = c[:, j]
    return full


class RowThreads:
    """A few threads that run a serial kernel (one that releases the GIL) on interleaved rows at once.

    For a latency-bound caller on a small machine (the controller node's exact search): unlike numba's
    parallel layer (OpenMP here), an idle thread sleeps instead of spinning, and calls from several
    threads are safe. Thread i takes rows i, i + k, ... (neighbouring candidates cost alike, so the
    shares balance); the caller's thread takes the first share, and each row is computed as serially.
    """

    def __init__(self, threads: int, min_rows: int = 32) -> None:
        self.threads = max(1, int(threads))
        self.min_rows = min_rows  # fewer rows than this run on the caller's thread alone
        self._pool = (ThreadPoolExecutor(self.threads - 1, thread_name_prefix="rows") if self.threads > 1
                      else None)

    def map_rows(self, kernel: Callable[[slice], None], n: int) -> None:
        """Call kernel(rows) for the slices rows = i::k of range(n) (all rows at once below min_rows)."""
        if self._pool is None or n < self.min_rows:
            kernel(slice(0, n))
            return
        k = self.threads
        futures = [self._pool.submit(kernel, slice(i, n, k)) for i in range(1, k)]
        kernel(slice(0, n, k))
        for f in futures:
            f.result()


def step_batch(states, controls, params: SlipParams, parallel: bool | None = None,
               threads: RowThreads | None = None) -> BatchResult:
    """Return the outcomes of many steps at once; never raises per row (bad rows get a code).

    ``states`` is (N, 2) or (N, 5); ``controls`` is (N,), (N, 1) theta or (N, 4) full controls.
    ``parallel`` (default: N >= 256) spreads rows over all cores with numba; ``threads`` instead splits
    them over a :class:`RowThreads` (the results are the same bits either way).
    """
    s = np.atleast_2d(np.asarray(states, dtype=float))
    if s.shape[1] == 2:
        s5 = np.zeros((s.shape[0], 5))
        s5[:, 1], s5[:, 4] = s[:, 0], s[:, 1]
        s = s5
    elif s.shape[1] != 5:
        raise ValueError(f"states must be (N, 2) or (N, 5), got {s.shape}")
    c = np.asarray(controls, dtype=float)
    if c.ndim == 1:
        c = c[:, None]
    if c.shape[1] == 1:
        c = expand_controls(c, ("touchdown_angle",), params)
    if c.shape != (s.shape[0], 4):
        raise ValueError(f"controls must be (N,), (N, 1) or (N, 4) for N={s.shape[0]}, got {c.shape}")
    s = np.array(s, dtype=float, order="C")  # a copy: rows beyond the stated bounds become NaN (NON_FINITE)
    c = np.ascontiguousarray(c)
    s[(np.abs(s[:, 1]) > MAX_APEX_SPEED) | (np.abs(s[:, 3]) > MAX_APEX_SPEED)
      | (s[:, 4] > MAX_APEX_HEIGHT_RATIO * params.leg_length)] = np.nan
    n = s.shape[0]
    out = np.empty((n, dyn.N_OUT))
    codes = np.empty(n, dtype=np.int64)
    args = _kernel_args(params)
    if threads is not None:
        threads.map_rows(lambda r: dyn.step_serial(s[r], c[r], *args, out[r], codes[r]), n)
    else:
        if parallel is None:
            parallel = n >= 256
        (dyn.step_batch if parallel else dyn.step_serial)(s, c, *args, out, codes)
    bad = ~((np.abs(c[:, 0]) < math.pi / 2) & (c[:, 2] > 0) & (c[:, 3] > 0)) & (codes != _NON_FINITE)
    codes[bad] = _NON_FINITE
    return BatchResult(codes=codes, apex=out[:, 0:5], times=out[:, dyn.OUT_TIMES])


def rollout(x0, schedules, params: SlipParams) -> tuple[np.ndarray, np.ndarray]:
    """Return (apexes (M, N, 5), ok (M,)) of M control schedules (M, N, 4) run for N steps from apex x0.

    The steps and their admission are ``step_batch``'s (the same bits for every schedule that succeeds),
    in one compiled loop: no Python between the steps, so a short schedule costs its physics (~50 us a
    step) instead of the ~0.25 ms a step of calling ``step_batch`` once per step. The apexes of a schedule
    after its first failed step are NaN.
    """
    x = np.ascontiguousarray(x0, dtype=float).ravel()
    sch = np.ascontiguousarray(schedules, dtype=float)
    if x.shape != (5,) or sch.ndim != 3 or sch.shape[2] != 4:
        raise ValueError(f"rollout takes an apex (5,) and schedules (M, N, 4), got {x.shape} and {sch.shape}")
    apexes = np.empty((sch.shape[0], sch.shape[1], 5))
    ok = np.empty(sch.shape[0], dtype=np.bool_)
    dyn.rollout_serial(x, sch, *_kernel_args(params), MAX_APEX_SPEED, MAX_APEX_HEIGHT_RATIO * params.leg_length,
                       apexes, ok)
    return apexes, ok


@dataclass(frozen=True)
class Trajectory:
    """Full body trajectory of one step: time (s), position and velocity (m, m/s), phase labels."""

    t: np.ndarray
    position: np.ndarray  # (n, 3)
    velocity: np.ndarray  # (n, 3)
    phase: np.ndarray  # 0 descent, 1 compression, 2 decompression, 3 ascent
    result: StepResult


def trajectory(state, control, params: SlipParams, flight_samples: int = 40) -> Trajectory:
    """Return the sampled trajectory of one step (flight in closed form, stance as integrated)."""
    res = step(state, control, params)
    s = _as_state3d(state)
    c = _as_control(control, params)
    g = params.gravity
    t_td = res.t_touchdown
    ts, ps, vs, ph = [], [], [], []
    if math.isfinite(t_td):
        tt = np.linspace(0.0, t_td, flight_samples)
        ts.append(tt)
        ps.append(np.c_[s[0] + s[1] * tt, s[2] + s[3] * tt, s[4] - 0.5 * g * tt**2])
        vs.append(np.c_[np.full_like(tt, s[1]), np.full_like(tt, s[3]), -g * tt])
        ph.append(np.zeros_like(tt, dtype=int))
        # re-run stance with recording
        theta, phi, kc, kd = c
        l0 = params.leg_length
        rec = np.empty((200_000, 7))
        sout = np.empty(9)
        _, nrec = dyn.stance_kernel(
            -l0 * math.sin(theta) * math.cos(phi), -l0 * math.sin(theta) * math.sin(phi), l0 * math.cos(theta),
            s[1], s[3], -g * t_td, params.mass, l0, g, kc, kd, params.damping, params.collapse_ratio, sout, rec,
        )
        r = rec[:nrec]
        fx, fy = res.foot
        ts.append(t_td + r[:, 0])
        ps.append(np.c_[fx + r[:, 1], fy + r[:, 2], r[:, 3]])
        vs.append(r[:, 4:7])
        t_b = res.t_bottom - t_td if math.isfinite(res.t_bottom) else np.inf
        ph.append(np.where(r[:, 0] <= t_b, 1, 2))
        if res.success or res.failure == Failure.APEX_TOO_LOW:
            lo = res.t_liftoff
            up = res.t_apex - lo
            tt = np.linspace(0.0, up, flight_samples)
            p0 = ps[-1][-1]
            v0 = vs[-1][-1]
            ts.append(lo + tt)
            ps.append(np.c_[p0[0] + v0[0] * tt, p0[1] + v0[1] * tt, p0[2] + v0[2] * tt - 0.5 * g * tt**2])
            vs.append(np.c_[np.full_like(tt, v0[0]), np.full_like(tt, v0[1]), v0[2] - g * tt])
            ph.append(np.full_like(tt, 3, dtype=int))
    if not ts:
        z = np.zeros((0, 3))
        return Trajectory(np.zeros(0), z, z, np.zeros(0, dtype=int), res)
    return Trajectory(np.concatenate(ts), np.vstack(ps), np.vstack(vs), np.concatenate(ph), res)


def energy(state, params: SlipParams) -> float:
    """Return the mechanical energy (J) of an apex state (kinetic + potential, zero at ground)."""
    s = _as_state3d(state)
    return 0.5 * params.mass * (s[1] ** 2 + s[3] ** 2) + params.mass * params.gravity * s[4]
