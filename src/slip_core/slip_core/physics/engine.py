"""A physics-engine plant: the SLIP hopper as a MuJoCo model, stepped apex to apex like the exact map.

The model is written (MJCF) from the same :class:`SlipParams` as the exact map:

- a point-like body (the hip) of mass ``m (1 - foot_mass)`` (less a nearly massless leg) on three slide
  joints (x, y, z): it translates and never rotates, as the SLIP's point mass;
- a leg on a ball joint at the hip (passive in stance: no hip torque, as the SLIP's pin foot) and a
  prismatic spring of rest length l0 along it, its stiffness set to k_c and switched to k_d at the
  bottom; the leg cannot extend beyond l0 (a joint limit) nor compress beyond the collapse length;
- a foot of mass ``m foot_mass`` at the leg's end, a small sphere that touches the ground through
  MuJoCo's soft contact (time constant ``contact``, critically damped) with Coulomb friction ``mu``.

One step starts at an apex: the body at the apex state, the leg placed at the commanded angles at
rest length, at rest relative to the body (an ideal swing actuator in flight; the foot moves with
the body).  Touchdown, bottom and lift-off are events of the engine's own trajectory: the first
contact, the leg's compression rate turning from negative, and the last contact.  After lift-off
the leg snaps to rest length against its limit (the light foot's momentum is shared with the body,
as on a robot) and the next apex is where the body's vertical speed turns negative, interpolated
inside the last engine step.  The body's state is the apex state (what a hip sensor measures).

What an engine can do and the map cannot: the foot slips when the friction cone cannot hold the leg
force (``FOOT_SLIPPED``, a slide of more than ``slip_limit`` l0 along the ground during stance).

As ``foot_mass`` -> 0, ``contact`` -> 0 (and ``dt`` with it) and ``foot_radius`` -> 0 the map
converges to the exact one (docs/reproduction.md, "A MuJoCo hopper").  MuJoCo is imported when an
engine plant is first built, so the run-time path does not pay for it otherwise.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from .dynamics import MAX_STANCE_PERIODS
from .failures import Failure
from .maps import StepResult
from .params import SlipParams

#: MuJoCo's constraint impedance of the foot contact: 0.99 at first touch to 0.9999 beyond 1 mm.  A soft
#: constraint settles at a violation of (1 - d) a0 / (d k), a0 being the foot's unconstrained acceleration
#: under the leg force; a light foot under a 100 kg body's spring has a0 ~ 10^4 m/s^2, so MuJoCo's default
#: (0.9-0.95) sinks it by centimetres and lets it creep along the ground.  This keeps both under 0.1 mm.
SOLIMP = "0.99 0.9999 0.001 0.5 2"
#: The engine plants by name (``--plant engine=NAME``); "exact" is the analytic map.
ENGINES = ("exact", "mujoco")


@dataclass(frozen=True)
class EngineSettings:
    """How the engine's hopper is built and stepped (SI units); the defaults suggest a real hopper.

    5 % of the mass in the foot is a light robot leg's share (the foot, shank and spring carriage of
    a hopping robot are 5-10 % of it); mu = 0.8 is rubber on concrete; a 2 ms contact time constant
    is a stiff rubber sole (about 10^6 N/m under a 5 kg foot).
    """

    foot_mass: float = 0.05  # share of the total mass in the foot (the body has the rest)
    mu: float = 0.8  # Coulomb friction coefficient, foot on ground
    contact: float = 0.002  # s, contact time constant (MuJoCo solref; smaller is stiffer)
    dt: float = 1e-4  # s, engine time step
    foot_radius: float = 0.002  # m, the foot's contact sphere
    slip_limit: float = 0.05  # a foot slide over this * l0 in one stance is FOOT_SLIPPED

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"engine {f.name} must be a positive finite number, got {v!r}")
        if not self.foot_mass < 0.5:
            raise ValueError(f"engine foot_mass={self.foot_mass:g}: the foot's share must be below 0.5")
        if self.dt > 1e-3:
            raise ValueError(f"engine dt={self.dt:g} s: at most 1e-3 s")
        if self.contact < 2 * self.dt:
            raise ValueError(f"engine contact={self.contact:g} s: the contact time constant must be at least "
                             f"2 dt ({2 * self.dt:g} s; MuJoCo's soft contact is not resolved below it)")

    def to_dict(self) -> dict:
        """Return every field (JSON-able)."""
        return asdict(self)


def hopper_mjcf(params: SlipParams, engine: EngineSettings) -> str:
    """Return the MJCF text of the hopper for these physical parameters and engine settings."""
    m, l0, g = params.mass, params.leg_length, params.gravity
    m_foot = m * engine.foot_mass
    m_leg = 1e-4 * m_foot  # the leg's carriage between hip and foot: nearly massless, but a body needs mass
    m_body = m - m_foot - m_leg  # the hopper's total mass is the map's
    r = engine.foot_radius
    i_body = 1e-3 * m_body * l0 * l0  # the body never rotates (slide joints): its inertia only has to exist
    i_leg = m_leg * l0 * l0
    i_foot = 0.4 * m_foot * r * r
    compress = (1.0 - params.collapse_ratio) * l0
    return f"""<mujoco model="slip_hopper">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{engine.dt!r}" gravity="0 0 {-g!r}" integrator="Euler" cone="elliptic" noslip_iterations="10"/>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <geom name="ground" type="plane" size="0 0 1" contype="1" conaffinity="1" friction="{engine.mu!r} 0 0"
          solref="{engine.contact!r} 1" solimp="{SOLIMP}" condim="3"/>
    <body name="body" pos="0 0 {l0!r}">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="z" type="slide" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{m_body!r}" diaginertia="{i_body!r} {i_body!r} {i_body!r}"/>
      <body name="leg">
        <joint name="hip" type="ball" damping="0"/>
        <inertial pos="0 0 {-0.5 * l0!r}" mass="{m_leg!r}" diaginertia="{i_leg!r} {i_leg!r} {i_leg!r}"/>
        <body name="foot" pos="0 0 {-(l0 - r)!r}">
          <joint name="spring" type="slide" axis="0 0 -1" range="{-compress!r} 0" stiffness="{params.stiffness!r}"
                 springref="0" damping="{params.damping!r}" solreflimit="{engine.contact!r} 1"/>
          <geom name="foot" type="sphere" size="{r!r}" contype="1" conaffinity="1"
                friction="{engine.mu!r} 0 0" solref="{engine.contact!r} 1" solimp="{SOLIMP}" condim="3"/>
          <inertial pos="0 0 0" mass="{m_foot!r}" diaginertia="{i_foot!r} {i_foot!r} {i_foot!r}"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


@dataclass(frozen=True)
class EngineTrace:
    """The engine's own trajectory of one step: time from the apex (s), body and foot positions (n, 3) in m."""

    t: np.ndarray
    body: np.ndarray
    foot: np.ndarray
    phase: np.ndarray  # 0 descent, 1 compression, 2 decompression, 3 ascent


class MujocoHopper:
    """The hopper in MuJoCo: :meth:`step` is one apex-to-apex step, with the exact map's StepResult."""

    #: Leg compression rate (m/s) below which the leg counts as settled at rest length after lift-off.
    SETTLED_RATE = 1e-3
    #: Compression (share of l0) within which the leg counts as at rest length (lift-off, settled).
    REST_TOLERANCE = 1e-3
    #: Engine steps per call in stance between event checks (a chunk with an event is re-taken step by step).
    CHUNK = 16

    def __init__(self, params: SlipParams, engine: EngineSettings | None = None) -> None:
        import mujoco  # only here: an engine plant is the one user of the engine

        self._mj = mujoco
        self.params = params
        self.engine = engine or EngineSettings()
        self.model = mujoco.MjModel.from_xml_string(hopper_mjcf(params, self.engine))
        self.data = mujoco.MjData(self.model)
        m = self.model
        jid = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in ("x", "hip", "spring")}
        self._q_body = int(m.jnt_qposadr[jid["x"]])  # x, y, z follow
        self._v_body = int(m.jnt_dofadr[jid["x"]])
        self._q_hip = int(m.jnt_qposadr[jid["hip"]])  # quaternion, 4
        self._q_spring = int(m.jnt_qposadr[jid["spring"]])
        self._v_spring = int(m.jnt_dofadr[jid["spring"]])
        self._j_spring = jid["spring"]
        self._foot_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "foot")
        self._body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "body")
        self._full = mujoco.mjtState.mjSTATE_INTEGRATION  # what mj_getState must keep to re-take a chunk
        #: When True every step records its trace and keeps it in ``last`` (the simulator's markers then draw
        #: the step it took instead of stepping it again).
        self.keep_trace = False
        self.last: tuple[tuple, EngineTrace] | None = None  # ((state, control), trace) of the last step

    # ------------------------------------------------------------------ one step
    def step(self, state, control, record: bool = False) -> StepResult | tuple[StepResult, EngineTrace]:
        """Return the outcome of one engine step from apex state (x, vx, y, vy, z) under (theta, phi, k_c, k_d).

        With ``record`` the engine's trajectory (:class:`EngineTrace`) is returned beside it.
        """
        mj, m, d, p, e = self._mj, self.model, self.data, self.params, self.engine
        s = np.asarray(state, dtype=float).ravel()
        if s.size == 2:  # (vx, z)
            s = np.array([0.0, s[0], 0.0, 0.0, s[1]])
        theta, phi, kc, kd = (float(v) for v in control)
        trace: list[tuple] = []
        recording = record or self.keep_trace
        ev = {"t_td": math.nan, "t_b": math.nan, "t_lo": math.nan, "foot": (math.nan, math.nan), "min_leg": math.nan}

        def result(code: Failure, apex=None, t_apex=math.nan):
            r = StepResult(code, np.full(5, np.nan) if apex is None else np.asarray(apex, dtype=float), ev["t_td"],
                           ev["t_b"], ev["t_lo"], t_apex, ev["foot"], ev["min_leg"])
            if not recording:
                return r
            a = np.array(trace, dtype=float).reshape(-1, 8)
            tr = EngineTrace(a[:, 0], a[:, 1:4], a[:, 4:7], a[:, 7].astype(int))
            if self.keep_trace:
                self.last = ((tuple(s.tolist()), (theta, phi, kc, kd)), tr)
            return (r, tr) if record else r

        def sample(phase: int) -> None:
            if recording:
                trace.append((d.time, *d.xpos[self._body], *d.xpos[self._foot_body], phase))

        if not np.all(np.isfinite(s)) or not all(math.isfinite(v) for v in (theta, phi, kc, kd)) \
                or not (abs(theta) < 0.5 * math.pi and kc > 0.0 and kd > 0.0) or s.size != 5:
            return result(Failure.NON_FINITE)  # as step_batch answers a row it cannot take
        l0, g, r_foot = p.leg_length, p.gravity, e.foot_radius
        # descent: the body and the leg at rest length fall as one rigid piece and nothing touches, so the
        # engine's state just before the contact is written in closed form (the engine would only add its
        # integration error of a ballistic arc)
        clearance = s[4] - (l0 - r_foot) * math.cos(theta) - r_foot
        if s[4] - l0 * math.cos(theta) < 0.0 or clearance < 0.0:
            return result(Failure.NO_TOUCHDOWN)
        t_free = max(0.0, math.sqrt(2.0 * clearance / g) - 2.0 * e.dt)
        if recording:
            for tt in np.linspace(0.0, t_free, max(2, int(t_free / 0.01))):
                self._place(s, theta, phi, tt)
                sample(0)
        self._place(s, theta, phi, t_free)
        m.jnt_stiffness[self._j_spring] = kc
        while d.ncon == 0:
            mj.mj_step(m, d)
            if d.time > t_free + 100 * e.dt:
                return result(Failure.NO_TOUCHDOWN)
        ev["t_td"] = float(d.time)
        foot0 = d.xpos[self._foot_body, :2].copy()
        ev["foot"] = (float(foot0[0]), float(foot0[1]))
        # stance: chunks of CHUNK engine steps; a chunk in which an event or a failure happened is taken again
        # one step at a time from its start, so every event is located to one engine step
        t_max = ev["t_td"] + MAX_STANCE_PERIODS * 2.0 * math.pi / math.sqrt(min(kc, kd) / p.mass)
        collapse = -(1.0 - p.collapse_ratio) * l0 * (1.0 - 1e-6)
        slip = e.slip_limit * l0
        qs, vs = self._q_spring, self._v_spring
        state0 = np.empty(mj.mj_stateSize(m, self._full))
        min_leg = l0
        compressing = True
        rest = -self.REST_TOLERANCE * l0  # the leg counts as at rest length above this compression
        chunk = self.CHUNK

        def failed(q: float) -> Failure | None:
            """Return the stance failure the engine is in now (None while the stance goes on)."""
            if not math.isfinite(q):
                return Failure.NON_FINITE
            if d.xpos[self._body, 2] < 0.0:
                return Failure.BODY_BELOW_GROUND
            if q <= collapse:
                return Failure.LEG_COLLAPSED
            if d.time > t_max:
                return Failure.STANCE_TIMEOUT
            if math.hypot(d.xpos[self._foot_body, 0] - foot0[0], d.xpos[self._foot_body, 1] - foot0[1]) > slip:
                return Failure.FOOT_SLIPPED
            return None

        while True:
            if chunk > 1:
                mj.mj_getState(m, d, state0, self._full)
            mj.mj_step(m, d, nstep=chunk)
            q, qd = float(d.qpos[qs]), float(d.qvel[vs])
            failure = failed(q)
            event = (qd >= 0.0) if compressing else (d.ncon == 0 and q >= rest)
            if chunk > 1 and (failure is not None or event):
                mj.mj_setState(m, d, state0, self._full)
                chunk = 1
                continue
            min_leg = min(min_leg, l0 + q)
            ev["min_leg"] = min_leg
            sample(1 if compressing else 2)
            if failure is not None:
                return result(failure)
            if compressing and qd >= 0.0:
                compressing = False
                ev["t_b"] = float(d.time)
                m.jnt_stiffness[self._j_spring] = kd
                chunk = self.CHUNK
            elif not compressing and d.ncon == 0 and q >= rest:  # off the ground at rest length: lifted off
                break
            elif not compressing and chunk == 1 and not event:
                chunk = self.CHUNK
        ev["t_lo"] = float(d.time)
        v_lo = d.qvel[self._v_body:self._v_body + 3]
        if v_lo[0] < 0.0:
            return result(Failure.FELL_BACKWARD)
        if v_lo[2] < 0.0:
            return result(Failure.TAKEOFF_DOWNWARD)
        # ascent: the leg snaps to rest length against its limit; once it is settled (and the foot is off the
        # ground) the whole hopper is ballistic again and the apex follows in closed form
        t_snap = ev["t_lo"] + 1.0
        while d.qvel[self._v_body + 2] > 0.0 and (abs(d.qvel[vs]) >= self.SETTLED_RATE or d.ncon > 0
                                                   or d.qpos[qs] < rest):
            mj.mj_step(m, d, nstep=10)
            sample(3)
            if d.time > t_snap:
                return result(Failure.STANCE_TIMEOUT)
        x, y, z = (float(v) for v in d.qpos[self._q_body:self._q_body + 3])
        vx, vy, vz = (float(v) for v in d.qvel[self._v_body:self._v_body + 3])
        z += l0
        t_up = vz / g  # < 0 when the apex came within the last engine steps: back to it
        apex = np.array([x + vx * t_up, vx, y + vy * t_up, vy, z + vz * t_up - 0.5 * g * t_up * t_up])
        if recording:
            dz = d.xpos[self._foot_body] - d.xpos[self._body]
            t0 = float(d.time)
            for tt in np.linspace(0.0, t_up, max(2, int(abs(t_up) / 0.01)))[1:]:
                zz = z + vz * tt - 0.5 * g * tt * tt
                trace.append((t0 + tt, x + vx * tt, y + vy * tt, zz, x + vx * tt + dz[0], y + vy * tt + dz[1],
                              zz + dz[2], 3))
        code = Failure.APEX_TOO_LOW if apex[4] < p.min_apex_height_ratio * l0 else Failure.NONE
        return result(code, apex, float(d.time) + t_up)

    def _place(self, s: np.ndarray, theta: float, phi: float, t: float) -> None:
        """Set the engine t s after apex s: the body on its ballistic arc, the leg at (theta, phi) and rest length."""
        mj, m, d = self._mj, self.model, self.data
        mj.mj_resetData(m, d)
        d.time = t
        g = self.params.gravity
        d.qpos[self._q_body:self._q_body + 3] = (s[0] + s[1] * t, s[2] + s[3] * t,
                                                 s[4] - 0.5 * g * t * t - self.params.leg_length)
        d.qvel[self._v_body:self._v_body + 3] = (s[1], s[3], -g * t)
        d.qpos[self._q_hip:self._q_hip + 4] = _leg_quaternion(theta, phi)
        mj.mj_forward(m, d)


def _leg_quaternion(theta: float, phi: float) -> tuple[float, float, float, float]:
    """Return the hip's quaternion (w, x, y, z) that turns the leg from straight down to angles (theta, phi)."""
    # the axis is (0, 0, -1) x d for d = (sin t cos p, sin t sin p, -cos t): (sin p, -cos p, 0)
    h = 0.5 * theta
    return (math.cos(h), math.sin(h) * math.sin(phi), -math.sin(h) * math.cos(phi), 0.0)
