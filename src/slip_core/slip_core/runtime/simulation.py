"""The simulator's step logic, independent of ROS: apexes, deadlines, command checks, fallbacks.

The ROS node (slip_sim_node) owns the clock and the topics; this class owns the physics and the
rules: which command is applied at each step, why a command is rejected, what the fallback is,
when a perturbation hits, what happens after a fall.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..physics.failures import Failure
from ..physics.params import PAPER_2D, PAPER_THETA0, SPRINTER_3D, ControlBounds, SlipParams
from ..physics.plant import OPTION_FIELDS, Plant

FALLBACKS = ("hold_last", "nominal", "lqr")
ON_FALL = ("stop", "reset")


@dataclass(frozen=True, kw_only=True)
class ModelDefaults:
    """What the model fixes where a setting says 'the model's' (<0): body, reference apex, control, earliest angle."""

    params: SlipParams
    nominal_control: tuple[float, float, float, float]  # rad, rad, N/m, N/m
    earliest_angle: float  # rad: the smallest admissible touchdown angle
    apex_speed: float  # m/s
    apex_height: float  # m

    @classmethod
    def of(cls, model: str) -> ModelDefaults:
        """Return the defaults of '2d' (Bhounsule et al.'s gait) or '3d' (the sprinter's reference gait)."""
        if model == "3d":
            from ..physics.gaits import fit_sprinter_gait

            gait = fit_sprinter_gait()
            # the sprinter's apex is below l cos(5 deg): 25 deg leaves the controller time before touchdown
            return cls(params=SPRINTER_3D, nominal_control=tuple(gait.control()), earliest_angle=math.radians(25.0),
                       apex_speed=gait.apex_speed, apex_height=gait.apex_height)
        return cls(params=PAPER_2D, nominal_control=(PAPER_THETA0, 0.0, PAPER_2D.stiffness, PAPER_2D.stiffness),
                   earliest_angle=math.radians(5.0), apex_speed=2.5, apex_height=1.075)


@dataclass(frozen=True)
class SimConfig:
    """Everything the simulator needs, in SI units."""

    params: SlipParams = PAPER_2D
    model: str = "2d"
    initial_state: tuple[float, float, float, float, float] = (0.0, 2.5, 0.0, 0.0, 1.075)  # x, vx, y, vy, z
    nominal_control: tuple[float, float, float, float] = (PAPER_THETA0, 0.0, 10_000.0, 10_000.0)
    fallback: str = "lqr"  # a miss gets the one-step LQR for the apex (2D): it keeps the hopper up
    on_fall: str = "reset"
    actuation_margin: float = 0.010  # s, leg placement time subtracted from the fall time
    min_budget: float = 0.020  # s, the controller always gets at least this long
    bounds: ControlBounds = field(default_factory=lambda: ControlBounds(
        touchdown_angle=(math.radians(1.0), math.radians(75.0)),
        azimuth=(-math.radians(45.0), math.radians(45.0)),
        stiffness_compression=(1_000.0, 100_000.0), stiffness_decompression=(1_000.0, 100_000.0)))
    earliest_angle: float = math.radians(5.0)  # smallest admissible theta: the earliest touchdown
    perturb_every: int = 0  # steps between random apex perturbations (0 = none)
    perturb_std: tuple[float, float, float, float, float] = (0.0, 0.1, 0.0, 0.0, 0.01)
    perturb_seed: int = 0
    plant: Plant = field(default_factory=Plant)  # how the true hopper differs from params (default: not at all)

    def __post_init__(self) -> None:
        if self.model not in ("2d", "3d"):
            raise ValueError(f"model must be '2d' or '3d', got {self.model!r}")
        if self.fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}, got {self.fallback!r}")
        if self.on_fall not in ON_FALL:
            raise ValueError(f"on_fall must be one of {ON_FALL}, got {self.on_fall!r}")
        s = np.asarray(self.initial_state, dtype=float)
        if s.shape != (5,) or not np.all(np.isfinite(s)) or s[4] <= 0:
            raise ValueError(f"initial state must be 5 finite numbers with z > 0, got {list(s)}")

    @classmethod
    def from_settings(cls, s, defaults: ModelDefaults | None = None) -> SimConfig:
        """Return the simulator's configuration of a settings snapshot (SimSettings), the model's defaults filled in."""
        d = defaults or ModelDefaults.of(s.model)
        theta_min = s.min_touchdown_angle if s.min_touchdown_angle >= 0 else d.earliest_angle
        bounds = cls().bounds
        return cls(params=d.params, model=s.model,
                   initial_state=(0.0, s.initial_vx if s.initial_vx >= 0 else d.apex_speed, s.initial_y, s.initial_vy,
                                  s.initial_z if s.initial_z > 0 else d.apex_height),
                   nominal_control=d.nominal_control, fallback=s.fallback, on_fall=s.on_fall,
                   actuation_margin=s.actuation_margin, min_budget=s.min_budget, earliest_angle=theta_min,
                   bounds=replace(bounds, touchdown_angle=(theta_min, bounds.touchdown_angle[1])),
                   perturb_every=s.perturb_every,
                   perturb_std=(0.0, s.perturb_std_vx, 0.0, s.perturb_std_vy, s.perturb_std_z),
                   perturb_seed=s.perturb_seed,
                   plant=Plant.from_options({n: s.value(f"plant.{n}") for n in OPTION_FIELDS}))


@dataclass(frozen=True)
class Apex:
    """An apex to publish: step index, state (x, vx, y, vy, z) and timing (s)."""

    step: int
    state: np.ndarray  # as sensed (the true apex plus the plant's sensing noise)
    time_to_touchdown: float  # nominal fall time for the earliest admissible angle
    budget: float  # time from apex to the command deadline (sim time)


@dataclass(frozen=True)
class Outcome:
    """What happened in one step (the StepOutcome message's content)."""

    step: int
    failure: Failure
    control: tuple[float, float, float, float]
    controller: str
    fallback_applied: bool
    deadline_missed: bool
    rejected: bool
    command_latency: float  # s, NaN when no valid command arrived
    next_state: np.ndarray  # NaN on failure
    duration: float  # s of sim time from this apex to the next (or to the failure)
    foot: tuple[float, float]
    reset: bool  # the simulator reset to the initial state after a fall

    @property
    def success(self) -> bool:
        """Return True when the step reached the next apex."""
        return self.failure == Failure.NONE


class Simulator:
    """Steps the exact SLIP map once per apex with the command received (or the fallback)."""

    def __init__(self, config: SimConfig) -> None:
        self.cfg = config
        config.plant.prepare(config.params)  # an engine plant compiles its model now, not in the first step
        self.state = np.asarray(config.initial_state, dtype=float).copy()
        self.sensed = self.state.copy()  # the last published apex, as sensed
        self.step_index = 0
        self.last_control = tuple(float(v) for v in config.nominal_control)
        self.rng = np.random.default_rng(config.perturb_seed)
        self.pending = np.zeros(5)
        self.stopped = False
        self.reset_requested = False
        self._lqr = None  # built on first use by the 'lqr' fallback
        self.counts = {"steps": 0, "falls": 0, "deadline_misses": 0, "rejected": 0, "fallbacks": 0, "resets": 0,
                       "perturbations": 0}

    # ------------------------------------------------------------------ apex
    def apex(self) -> Apex:
        """Return the current apex with the time available for the command."""
        p = self.cfg.params
        z = float(self.state[4])
        z_td = min(z, p.leg_length * math.cos(self.cfg.earliest_angle))
        fall = math.sqrt(max(0.0, 2.0 * (z - z_td) / p.gravity))
        budget = max(self.cfg.min_budget, fall - self.cfg.actuation_margin)
        sensed = self.cfg.plant.sense(self.state, self.step_index)
        if self.cfg.model == "2d":
            sensed[2] = sensed[3] = 0.0
        self.sensed = sensed
        return Apex(self.step_index, sensed.copy(), fall, budget)

    # ------------------------------------------------------------------ commands
    def check(self, step: int, control: tuple[float, float, float, float]) -> str:
        """Return '' when the command may be applied to the current step, else the reason."""
        if step != self.step_index:
            return f"stale: command for step {step}, current step is {self.step_index}"
        c = np.asarray(control, dtype=float)
        if c.shape != (4,) or not np.all(np.isfinite(c)):
            return "non-finite command"
        b = self.cfg.bounds
        names = ("touchdown_angle", "azimuth", "stiffness_compression", "stiffness_decompression")
        for v, n in zip(c, names):
            lo, hi = getattr(b, n)
            if self.cfg.model == "2d" and n == "azimuth":
                if v != 0.0:
                    return "azimuth must be 0 in the 2D model"
                continue
            if not lo <= v <= hi:
                return f"{n} {v:.6g} outside [{lo:.6g}, {hi:.6g}]"
        return ""

    def fallback_control(self) -> tuple[float, float, float, float]:
        """Return the configured fallback command: last applied, nominal, or (2D) the one-step LQR's for this apex."""
        if self.cfg.fallback == "nominal":
            return tuple(float(v) for v in self.cfg.nominal_control)
        if self.cfg.fallback == "lqr" and self.cfg.model == "2d":
            if self._lqr is None:
                from ..control.lqr import OneStepLQR
                from ..control.regulator import paper_regulator

                self._lqr = OneStepLQR(paper_regulator(self.cfg.params))
            return self._lqr.solve(self.sensed[[1, 4]]).control()
        if self.cfg.fallback == "lqr":  # 3D: the reference gait's control
            return tuple(float(v) for v in self.cfg.nominal_control)
        return self.last_control

    def inject(self, delta: np.ndarray) -> None:
        """Queue an apex perturbation (x, vx, y, vy, z), applied at the next apex."""
        d = np.asarray(delta, dtype=float).ravel()
        if d.size == 2:
            d = np.array([0.0, d[0], 0.0, 0.0, d[1]])
        if d.size != 5 or not np.all(np.isfinite(d)):
            raise ValueError("perturbation must be 2 (dvx, dz) or 5 (dx, dvx, dy, dvy, dz) finite numbers")
        self.pending = self.pending + d

    def request_reset(self) -> None:
        """Return to the initial state at the next apex (after the step under way; a step boundary)."""
        self.reset_requested = True

    # ------------------------------------------------------------------ step
    def advance(self, control: tuple[float, float, float, float] | None, controller: str = "",
                rejected: bool = False, latency: float = math.nan) -> Outcome:
        """Apply the command (None = none valid arrived in time) and step to the next apex."""
        missed = control is None
        if missed:
            control = self.fallback_control()
            controller = f"fallback:{self.cfg.fallback}"
            self.counts["deadline_misses"] += 1
            self.counts["fallbacks"] += 1
        if rejected:
            self.counts["rejected"] += 1
        control = tuple(float(v) for v in control)
        r = self.cfg.plant.step(self.state, control, self.cfg.params, self.step_index)
        self.counts["steps"] += 1
        k = self.step_index
        self.step_index += 1
        reset = False
        if self.reset_requested and not r.success:
            self.reset_requested = False  # the fall's own reset (or stop) answers it
        if r.success:
            self.last_control = control
            nxt = r.apex.copy()
            if self.cfg.model == "2d":
                nxt[2] = nxt[3] = 0.0
            self.state = nxt
            self._maybe_perturb()
            duration = r.t_apex
            if self.reset_requested:  # ~/reset: the next apex is the initial state
                self.state = np.asarray(self.cfg.initial_state, dtype=float).copy()
                self.pending = np.zeros(5)
                self.counts["resets"] += 1
                self.reset_requested = False
                reset = True
        else:
            self.counts["falls"] += 1
            duration = r.t_liftoff if math.isfinite(r.t_liftoff) else (r.t_touchdown if math.isfinite(r.t_touchdown)
                                                                         else 0.0)
            if self.cfg.on_fall == "reset":
                self.state = np.asarray(self.cfg.initial_state, dtype=float).copy()
                self.last_control = tuple(float(v) for v in self.cfg.nominal_control)
                self.counts["resets"] += 1
                self.reset_requested = False
                reset = True
            else:
                self.stopped = True
        return Outcome(k, r.failure, control, controller, missed, missed, rejected, latency,
                       r.apex.copy(), float(duration), r.foot, reset)

    def perturb_now(self, delta: np.ndarray) -> None:
        """Apply a perturbation (2 or 5 components, as :meth:`inject`) to the current apex at once."""
        self.inject(delta)
        self._apply_pending()

    def _maybe_perturb(self) -> None:
        every = self.cfg.perturb_every
        if every > 0 and self.step_index % every == 0:
            self.pending = self.pending + self.rng.normal(0.0, 1.0, 5) * np.asarray(self.cfg.perturb_std)
        self._apply_pending()

    def _apply_pending(self) -> None:
        if np.any(self.pending != 0.0):
            s = self.state + self.pending
            if self.cfg.model == "2d":
                s[2] = s[3] = 0.0
            s[4] = max(s[4], 1e-3)
            self.state = s
            self.pending = np.zeros(5)
            self.counts["perturbations"] += 1
