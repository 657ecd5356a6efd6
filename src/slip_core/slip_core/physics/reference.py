"""Independent reference step: every phase integrated by scipy solve_ivp (DOP853) with events.

Used to check ``slip_core.dynamics`` (tests) and as the plain-scipy baseline in ``slip bench``.
It shares no code with the fast kernel except the failure codes.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

from .failures import Failure
from .params import SlipParams


def reference_step(
    state: tuple[float, float, float, float, float],
    control: tuple[float, float, float, float],
    params: SlipParams,
    rtol: float = 1e-13,
    atol: float = 1e-13,
    energy: dict | None = None,
) -> tuple[Failure, np.ndarray]:
    """Return (failure, next apex (x, vx, y, vy, z)) by integrating flight, stance and flight.

    With leg damping c the stance state carries the damper's work W (dW/dt = c (dl/dt)^2, J); a dict
    passed as ``energy`` receives ``damper_work`` and ``spring_energy_at_liftoff`` (J, lost with the
    massless leg) after a successful stance.
    """
    x0, vx0, y0, vy0, z0 = state
    theta, phi, kc, kd = control
    m, l0, g, c = params.mass, params.leg_length, params.gravity, params.damping
    nan = np.full(5, np.nan)
    zt = l0 * math.cos(theta)
    if z0 < zt:
        return Failure.NO_TOUCHDOWN, nan
    opts = dict(method="DOP853", rtol=rtol, atol=atol, dense_output=False)

    def fall(t, s):
        return [s[3], s[4], s[5], 0.0, 0.0, -g]

    def touchdown(t, s):
        return s[2] - zt

    touchdown.terminal, touchdown.direction = True, -1
    s0 = [x0, y0, z0, vx0, vy0, 0.0]
    if z0 > zt:
        sol = solve_ivp(fall, (0.0, 100.0), s0, events=touchdown, **opts)
        s_td = sol.y_events[0][0]
    else:
        s_td = np.array(s0)
    foot = np.array([s_td[0] + l0 * math.sin(theta) * math.cos(phi), s_td[1] + l0 * math.sin(theta) * math.sin(phi)])

    def stance(k):
        def f(t, s):
            r = np.array([s[0] - foot[0], s[1] - foot[1], s[2]])
            n = math.sqrt(r @ r)
            ldot = (r @ s[3:6]) / n
            force = k * (l0 - n) - c * ldot  # along the leg, N
            a = (force / (m * n)) * r
            return [s[3], s[4], s[5], a[0], a[1], a[2] - g, c * ldot * ldot]

        return f

    def bottom(t, s):
        return (s[0] - foot[0]) * s[3] + (s[1] - foot[1]) * s[4] + s[2] * s[5]

    def liftoff(t, s):
        r = np.array([s[0] - foot[0], s[1] - foot[1], s[2]])
        n = math.sqrt(r @ r)
        if c == 0.0:
            return n - l0
        return c * (r @ s[3:6]) / n - kd * (l0 - n)  # the leg force falls to zero while lengthening

    def ground(t, s):
        return s[2]

    bottom.terminal, bottom.direction = True, 1
    liftoff.terminal, liftoff.direction = True, 1
    ground.terminal, ground.direction = True, -1
    t_max = 2.0 * 2 * math.pi / math.sqrt(min(kc, kd) / m)  # as dynamics.MAX_STANCE_PERIODS
    sol = solve_ivp(stance(kc), (0.0, t_max), np.append(s_td, 0.0), events=[bottom, ground], **opts)
    if sol.t_events[1].size:
        return Failure.BODY_BELOW_GROUND, nan
    if not sol.t_events[0].size:
        return Failure.STANCE_TIMEOUT, nan
    s_b = sol.y_events[0][0]
    sol = solve_ivp(stance(kd), (0.0, t_max), s_b, events=[liftoff, ground], **opts)
    if sol.t_events[1].size:
        return Failure.BODY_BELOW_GROUND, nan
    if not sol.t_events[0].size:
        return Failure.STANCE_TIMEOUT, nan
    s_lo = sol.y_events[0][0]
    if energy is not None:
        leg = math.sqrt((s_lo[0] - foot[0]) ** 2 + (s_lo[1] - foot[1]) ** 2 + s_lo[2] ** 2)
        energy["damper_work"] = float(s_lo[6])
        energy["spring_energy_at_liftoff"] = 0.5 * kd * (l0 - leg) ** 2
    s_lo = s_lo[:6]
    if s_lo[3] < 0:
        return Failure.FELL_BACKWARD, nan
    if s_lo[5] < 0:
        return Failure.TAKEOFF_DOWNWARD, nan

    def apex(t, s):
        return s[5]

    apex.terminal, apex.direction = True, -1
    sol = solve_ivp(fall, (0.0, 100.0), s_lo, events=apex, **opts)
    s_a = sol.y_events[0][0]
    nxt = np.array([s_a[0], s_a[3], s_a[1], s_a[4], s_a[2]])
    if s_a[2] < params.min_apex_height_ratio * l0:
        return Failure.APEX_TOO_LOW, nxt
    return Failure.NONE, nxt
