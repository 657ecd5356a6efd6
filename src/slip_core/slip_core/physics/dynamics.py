"""Hybrid SLIP dynamics: closed-form flight, integrated stance, one apex-to-apex step.

Method.  Flight is ballistic and solved in closed form (touchdown time
``sqrt(2 (z0 - l0 cos(theta)) / g)``, apex from the lift-off vertical speed).  Stance is
integrated in Cartesian coordinates relative to the foot, ``r'' = (k/m)(l0/|r| - 1) r - g e_z``,
with the classical fourth-order Runge-Kutta method, step ``h = c / max(omega, |v|/|r|)`` taken
from the current state
(``omega = sqrt(max(k_c, k_d)/m)``, ``c`` = ``STEP_FRACTION``), compiled with numba.  The two
stance events, bottom (``r . v = 0``, where the stiffness switches from k_c to k_d) and
lift-off (``|r| = l0``), are located exactly on the integrator's own polynomial: the crossing
step is re-taken with a sub-step ``tau`` found by the secant/Illinois method on
``g(RK4(y, tau)) = 0`` to ~1e-15 s.  Measured against ``scipy.integrate.solve_ivp`` (DOP853,
rtol = atol = 1e-13) the next apex agrees to better than 1e-9 relative on the paper's grid
(``tests/test_dynamics.py``), and energy is conserved to ~1e-12 when k_c = k_d.

Everything here is plain-float numba code so that one step takes tens of microseconds and a
batch runs on all cores (``step_batch``).  The kernels release the GIL (``nogil``): a solve on the
controller's worker thread never holds up its executor (the watchdog) for the length of a batch.
``slip_core.physics.maps`` is the typed Python API.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .failures import Failure

#: RK4 step as a fraction of the fastest time scale (see module docstring).
STEP_FRACTION = 0.006
#: Stance longer than this many spring periods is a failure (STANCE_TIMEOUT); a running stance lasts
#: about half a period, and a stuck candidate must not cost a controller thousands of RK4 steps.
MAX_STANCE_PERIODS = 2.0

# Indices into the output row of step_kernel.
OUT_X, OUT_VX, OUT_Y, OUT_VY, OUT_Z = 0, 1, 2, 3, 4
OUT_T_TOUCHDOWN, OUT_T_BOTTOM, OUT_T_LIFTOFF, OUT_T_APEX = 5, 6, 7, 8
OUT_TIMES = slice(OUT_T_TOUCHDOWN, OUT_T_APEX + 1)  # the four event times, in that order (a view, not a copy)
OUT_FOOT_X, OUT_FOOT_Y, OUT_MIN_LEG = 9, 10, 11
OUT_LIFTOFF = 12  # 12..17: lift-off position (x, y, z) and velocity (vx, vy, vz)
N_OUT = 18

# The failure codes, as plain ints for numba: the one definition is slip_core.physics.failures.
_NONE, _FELL_BACKWARD = int(Failure.NONE), int(Failure.FELL_BACKWARD)
_BELOW_GROUND, _TAKEOFF_DOWN = int(Failure.BODY_BELOW_GROUND), int(Failure.TAKEOFF_DOWNWARD)
_APEX_LOW, _NO_TOUCHDOWN = int(Failure.APEX_TOO_LOW), int(Failure.NO_TOUCHDOWN)
_COLLAPSED, _NON_FINITE, _TIMEOUT = int(Failure.LEG_COLLAPSED), int(Failure.NON_FINITE), int(Failure.STANCE_TIMEOUT)


@njit(cache=True, inline="always")
def _acc(rx, ry, rz, vx, vy, vz, w2, cm, l0, g):
    # leg force along r: k (l0 - l) - c dl/dt, per unit mass; with cm = c / m = 0 the damper term is an
    # exact -0.0, so the undamped hopper's numbers are unchanged to the bit
    r = math.sqrt(rx * rx + ry * ry + rz * rz)
    s = w2 * (l0 / r - 1.0) - cm * ((rx * vx + ry * vy + rz * vz) / (r * r))
    return s * rx, s * ry, s * rz - g


@njit(cache=True, nogil=True)
def _rk4(rx, ry, rz, vx, vy, vz, h, w2, cm, l0, g):
    a1x, a1y, a1z = _acc(rx, ry, rz, vx, vy, vz, w2, cm, l0, g)
    hh = 0.5 * h
    r2x, r2y, r2z = rx + hh * vx, ry + hh * vy, rz + hh * vz
    v2x, v2y, v2z = vx + hh * a1x, vy + hh * a1y, vz + hh * a1z
    a2x, a2y, a2z = _acc(r2x, r2y, r2z, v2x, v2y, v2z, w2, cm, l0, g)
    r3x, r3y, r3z = rx + hh * v2x, ry + hh * v2y, rz + hh * v2z
    v3x, v3y, v3z = vx + hh * a2x, vy + hh * a2y, vz + hh * a2z
    a3x, a3y, a3z = _acc(r3x, r3y, r3z, v3x, v3y, v3z, w2, cm, l0, g)
    r4x, r4y, r4z = rx + h * v3x, ry + h * v3y, rz + h * v3z
    v4x, v4y, v4z = vx + h * a3x, vy + h * a3y, vz + h * a3z
    a4x, a4y, a4z = _acc(r4x, r4y, r4z, v4x, v4y, v4z, w2, cm, l0, g)
    h6 = h / 6.0
    return (
        rx + h6 * (vx + 2.0 * v2x + 2.0 * v3x + v4x),
        ry + h6 * (vy + 2.0 * v2y + 2.0 * v3y + v4y),
        rz + h6 * (vz + 2.0 * v2z + 2.0 * v3z + v4z),
        vx + h6 * (a1x + 2.0 * a2x + 2.0 * a3x + a4x),
        vy + h6 * (a1y + 2.0 * a2y + 2.0 * a3y + a4y),
        vz + h6 * (a1z + 2.0 * a2z + 2.0 * a3z + a4z),
    )


@njit(cache=True, inline="always")
def _event(kind, rx, ry, rz, vx, vy, vz, w2, cm, l0):
    if kind == 0:  # bottom: radial velocity r . v crosses zero upward
        return rx * vx + ry * vy + rz * vz
    r = math.sqrt(rx * rx + ry * ry + rz * rz)
    if cm == 0.0:
        return r - l0  # lift-off: |r| - l0 crosses zero upward
    # damped lift-off: the leg force k (l0 - l) - c dl/dt falls to zero while the leg lengthens (the ground
    # cannot pull); it comes before l = l0, where the force is already -c dl/dt < 0
    return cm * ((rx * vx + ry * vy + rz * vz) / r) - w2 * (l0 - r)


@njit(cache=True, nogil=True)
def _locate(kind, rx, ry, rz, vx, vy, vz, h, g0, g1, w2, cm, l0, g):
    """Return the sub-step tau in (0, h] where the event crosses zero (Illinois method)."""
    a, fa, b, fb = 0.0, g0, h, g1
    side = 0
    tau = b
    for _ in range(60):
        tau = (a * fb - b * fa) / (fb - fa)
        s = _rk4(rx, ry, rz, vx, vy, vz, tau, w2, cm, l0, g)
        ft = _event(kind, s[0], s[1], s[2], s[3], s[4], s[5], w2, cm, l0)
        if ft == 0.0 or (b - a) < 1e-15:
            break
        if (ft < 0.0) == (fa < 0.0):
            a, fa = tau, ft
            if side == -1:
                fb *= 0.5
            side = -1
        else:
            b, fb = tau, ft
            if side == 1:
                fa *= 0.5
            side = 1
        if abs(ft) < 1e-15 * l0:
            break
    return tau


@njit(cache=True, nogil=True)
def stance_kernel(rx, ry, rz, vx, vy, vz, m, l0, g, kc, kd, c, collapse, out, rec):
    """Integrate stance from touchdown with leg damping c (N s/m); return (failure code, n recorded rows).

    ``out[0:8]`` receives (t_bottom, t_liftoff, rx, ry, rz, vx, vy, vz, min_leg) relative to
    touchdown and the foot.  When ``rec`` has rows, (t, rx, ry, rz, vx, vy, vz) is recorded.
    """
    w2 = kc / m
    cm = c / m
    omega = math.sqrt(max(kc, kd) / m)
    t_max = MAX_STANCE_PERIODS * 2.0 * math.pi / math.sqrt(min(kc, kd) / m)
    t = 0.0
    kind = 0
    t_bottom = 0.0
    min_leg = l0
    nrec = 0
    maxrec = rec.shape[0]
    if maxrec > 0:
        rec[0, 0] = t
        rec[0, 1], rec[0, 2], rec[0, 3] = rx, ry, rz
        rec[0, 4], rec[0, 5], rec[0, 6] = vx, vy, vz
        nrec = 1
    g_prev = _event(0, rx, ry, rz, vx, vy, vz, w2, cm, l0)
    if g_prev >= 0.0:
        return _NO_TOUCHDOWN, nrec  # the leg would lengthen at contact: no stance
    code = _NONE
    while True:
        # step scaled to the fastest current time scale: spring (omega) or rotation (|v|/|r|)
        leg = math.sqrt(rx * rx + ry * ry + rz * rz)
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        h = STEP_FRACTION / max(omega, speed / leg)
        s = _rk4(rx, ry, rz, vx, vy, vz, h, w2, cm, l0, g)
        g_new = _event(kind, s[0], s[1], s[2], s[3], s[4], s[5], w2, cm, l0)
        step = h
        crossed = g_new >= 0.0
        if crossed:
            step = _locate(kind, rx, ry, rz, vx, vy, vz, h, g_prev, g_new, w2, cm, l0, g)
            s = _rk4(rx, ry, rz, vx, vy, vz, step, w2, cm, l0, g)
        rx, ry, rz, vx, vy, vz = s
        t += step
        leg = math.sqrt(rx * rx + ry * ry + rz * rz)
        if leg < min_leg:
            min_leg = leg
        if nrec < maxrec:
            rec[nrec, 0] = t
            rec[nrec, 1], rec[nrec, 2], rec[nrec, 3] = rx, ry, rz
            rec[nrec, 4], rec[nrec, 5], rec[nrec, 6] = vx, vy, vz
            nrec += 1
        if rz < 0.0:
            code = _BELOW_GROUND
            break
        if leg < collapse * l0:
            code = _COLLAPSED
            break
        if t > t_max:
            code = _TIMEOUT
            break
        if crossed:
            if kind == 0:
                kind = 1
                t_bottom = t
                w2 = kd / m
                g_prev = _event(1, rx, ry, rz, vx, vy, vz, w2, cm, l0)
                if g_prev >= 0.0:  # numerically at rest length already
                    break
                continue
            break
        g_prev = g_new
    out[0] = t_bottom
    out[1] = t
    out[2], out[3], out[4] = rx, ry, rz
    out[5], out[6], out[7] = vx, vy, vz
    out[8] = min_leg
    return code, nrec


@njit(cache=True, nogil=True)
def step_kernel(x0, vx0, y0, vy0, z0, theta, phi, kc, kd, m, l0, g, c, min_apex, collapse, out, rec):
    """One apex-to-apex step; fills ``out`` (N_OUT,) and returns the failure code (0 = ok)."""
    for i in range(N_OUT):
        out[i] = math.nan
    if not math.isfinite(x0 + vx0 + y0 + vy0 + z0 + theta + phi + kc + kd):  # NaN/inf anywhere
        return _NON_FINITE
    drop = z0 - l0 * math.cos(theta)
    if drop < 0.0:
        return _NO_TOUCHDOWN
    t_td = math.sqrt(2.0 * drop / g)
    st, ct = math.sin(theta), math.cos(theta)
    cp, sp = math.cos(phi), math.sin(phi)
    bx, by = x0 + vx0 * t_td, y0 + vy0 * t_td
    fx, fy = bx + l0 * st * cp, by + l0 * st * sp
    out[OUT_T_TOUCHDOWN] = t_td
    out[OUT_FOOT_X], out[OUT_FOOT_Y] = fx, fy
    sout = np.empty(9)
    code, _ = stance_kernel(
        -l0 * st * cp, -l0 * st * sp, l0 * ct, vx0, vy0, -g * t_td, m, l0, g, kc, kd, c, collapse, sout, rec
    )
    out[OUT_MIN_LEG] = sout[8]
    if code != _NONE:
        return code
    out[OUT_T_BOTTOM] = t_td + sout[0]
    t_lo = t_td + sout[1]
    out[OUT_T_LIFTOFF] = t_lo
    lx, ly, lz = fx + sout[2], fy + sout[3], sout[4]
    lvx, lvy, lvz = sout[5], sout[6], sout[7]
    out[OUT_LIFTOFF], out[OUT_LIFTOFF + 1], out[OUT_LIFTOFF + 2] = lx, ly, lz
    out[OUT_LIFTOFF + 3], out[OUT_LIFTOFF + 4], out[OUT_LIFTOFF + 5] = lvx, lvy, lvz
    if lvx < 0.0:
        return _FELL_BACKWARD
    if lvz < 0.0:
        return _TAKEOFF_DOWN
    t_up = lvz / g
    z1 = lz + 0.5 * lvz * t_up
    out[OUT_X] = lx + lvx * t_up
    out[OUT_VX] = lvx
    out[OUT_Y] = ly + lvy * t_up
    out[OUT_VY] = lvy
    out[OUT_Z] = z1
    out[OUT_T_APEX] = t_lo + t_up
    if z1 < min_apex:
        return _APEX_LOW
    return _NONE


@njit(cache=True, parallel=True, nogil=True)
def step_batch(states, controls, m, l0, g, c, min_apex, collapse, out, codes):
    """Run ``step_kernel`` over rows of states (N, 5) and controls (N, 4) in parallel."""
    n = states.shape[0]
    for i in prange(n):
        rec = np.empty((0, 7))
        codes[i] = step_kernel(
            states[i, 0], states[i, 1], states[i, 2], states[i, 3], states[i, 4],
            controls[i, 0], controls[i, 1], controls[i, 2], controls[i, 3],
            m, l0, g, c, min_apex, collapse, out[i], rec,
        )


@njit(cache=True, nogil=True)
def step_serial(states, controls, m, l0, g, c, min_apex, collapse, out, codes):
    """Run ``step_kernel`` over rows in one thread (for small batches inside a solve)."""
    n = states.shape[0]
    rec = np.empty((0, 7))
    for i in range(n):
        codes[i] = step_kernel(
            states[i, 0], states[i, 1], states[i, 2], states[i, 3], states[i, 4],
            controls[i, 0], controls[i, 1], controls[i, 2], controls[i, 3],
            m, l0, g, c, min_apex, collapse, out[i], rec,
        )


@njit(cache=True, nogil=True)
def rollout_serial(x0, schedules, m, l0, g, c, min_apex, collapse, max_speed, max_height, apexes, ok):
    """Run each control schedule (M, N, 4) for N steps from apex x0 in one thread: apexes (M, N, 5), ok (M,).

    Each step is ``step_kernel`` with ``step_batch``'s admission rules (a state beyond ``max_speed`` or
    ``max_height``, or a control with |theta| >= pi/2 or a stiffness <= 0, fails as NON_FINITE); a schedule
    stops at its first failed step, and the apexes from there on are NaN.
    """
    n_rows, n_steps = schedules.shape[0], schedules.shape[1]
    out = np.empty(N_OUT)
    rec = np.empty((0, 7))
    half_pi = 0.5 * math.pi
    for i in range(n_rows):
        s0, s1, s2, s3, s4 = x0[0], x0[1], x0[2], x0[3], x0[4]
        good = True
        for k in range(n_steps):
            if good:
                th, ph, kc, kd = schedules[i, k, 0], schedules[i, k, 1], schedules[i, k, 2], schedules[i, k, 3]
                if abs(s1) > max_speed or abs(s3) > max_speed or s4 > max_height:
                    good = False
                elif not (abs(th) < half_pi and kc > 0.0 and kd > 0.0):
                    good = False
                else:
                    good = step_kernel(s0, s1, s2, s3, s4, th, ph, kc, kd, m, l0, g, c, min_apex, collapse,
                                       out, rec) == _NONE
            if good:
                s0, s1, s2, s3, s4 = out[OUT_X], out[OUT_VX], out[OUT_Y], out[OUT_VY], out[OUT_Z]
                apexes[i, k, 0], apexes[i, k, 1], apexes[i, k, 2], apexes[i, k, 3], apexes[i, k, 4] = s0, s1, s2, s3, s4
            else:
                for j in range(5):
                    apexes[i, k, j] = math.nan
        ok[i] = good
