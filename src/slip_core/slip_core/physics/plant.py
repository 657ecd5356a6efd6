"""A plant that is not the model: how the simulated hopper differs from the one the controllers assume.

Every option is off by default, and with all of them off :meth:`Plant.step` is the exact map
(:func:`slip_core.physics.maps.step`) itself, bit for bit.  The options, as ``NAME=VALUE``:

- ``c``: viscous leg damping in stance (N s/m): energy is lost every step;
- ``mass``, ``leg``, ``k``: scale errors of the true mass, leg length and spring (the commanded
  stiffnesses are multiplied by ``k``);
- ``angle_noise`` (rad), ``k_noise`` (relative): actuation noise, sigma of the applied touchdown angle
  and stiffnesses around the commanded ones;
- ``delay`` (s): actuation delay; a command counts only if it arrives before the deadline minus this;
- ``sense_x``, ``sense_vx``, ``sense_y``, ``sense_vy``, ``sense_z``: apex sensing noise, sigma per
  component (m, m/s);
- ``ground`` (m): uneven ground, a height uniform in [-ground, +ground] for every step's touchdown;
- ``seed``: the seed of all of the above.  Draws depend only on (seed, step index), so a run and
  its offline re-run see the same noise;
- ``engine``: ``exact`` (the map, default) or ``mujoco``, the hopper in a physics engine
  (:mod:`slip_core.physics.engine`), with ``foot_mass`` (share of the mass in the foot), ``mu``
  (friction), ``contact`` (contact time constant, s) and ``dt`` (engine step, s).  The options above
  apply on top of either.
"""

from __future__ import annotations

import math
import threading
from dataclasses import asdict, dataclass, fields, replace
from functools import lru_cache

import numpy as np

from .engine import ENGINES, EngineSettings
from .maps import StepResult, step
from .params import SlipParams

#: NAME of ``--plant NAME=VALUE`` -> Plant field.
OPTION_FIELDS = {"c": "damping", "mass": "mass_scale", "leg": "leg_length_scale", "k": "stiffness_scale",
                 "angle_noise": "angle_noise", "k_noise": "stiffness_noise", "delay": "delay",
                 "sense_x": "sense_x", "sense_vx": "sense_vx", "sense_y": "sense_y", "sense_vy": "sense_vy",
                 "sense_z": "sense_z", "ground": "ground", "seed": "seed", "engine": "engine",
                 "foot_mass": "foot_mass", "mu": "mu", "contact": "contact", "dt": "dt"}
#: The options that build the engine's hopper (EngineSettings fields), and the ones that are not numbers.
ENGINE_FIELDS = ("foot_mass", "mu", "contact", "dt")
_TEXT, _INTEGER = ("engine",), ("seed",)
#: Random streams of a step (one generator per purpose, so one option never shifts another's draws).
_ACTUATION, _SENSING, _GROUND = 0, 1, 2


@dataclass(frozen=True)
class Plant:
    """The true hopper's deviations from the nominal model (SI units); the defaults are the model itself."""

    damping: float = 0.0  # N s/m
    mass_scale: float = 1.0
    leg_length_scale: float = 1.0
    stiffness_scale: float = 1.0
    angle_noise: float = 0.0  # rad, sigma
    stiffness_noise: float = 0.0  # relative sigma
    delay: float = 0.0  # s
    sense_x: float = 0.0  # m, sigma
    sense_vx: float = 0.0  # m/s
    sense_y: float = 0.0
    sense_vy: float = 0.0
    sense_z: float = 0.0
    ground: float = 0.0  # m, half-range of the ground height
    seed: int = 0
    engine: str = "exact"  # the map itself, or "mujoco"
    foot_mass: float = EngineSettings.foot_mass  # the engine's hopper (EngineSettings), unused by the map
    mu: float = EngineSettings.mu
    contact: float = EngineSettings.contact  # s
    dt: float = EngineSettings.dt  # s

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"plant engine={self.engine!r}: expected one of {', '.join(ENGINES)}")
        self.engine_settings()  # the engine's own checks (foot mass, contact against dt, ...)
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in _TEXT or f.name in ENGINE_FIELDS:
                continue
            if f.name == "seed":
                if not isinstance(v, int) or not 0 <= v < 2**32:
                    raise ValueError(f"plant seed must be an integer in [0, 2^32), got {v!r}")
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"plant {_option(f.name)} must be a finite number, got {v!r}")
            if f.name.endswith("_scale"):
                if not 0.5 <= v <= 2.0:
                    raise ValueError(f"plant {_option(f.name)}={v:g}: a scale error must be in [0.5, 2]")
            elif v < 0:
                raise ValueError(f"plant {_option(f.name)}={v:g}: must be >= 0")
        if self.damping > 1000.0 or self.angle_noise > 0.2 or self.stiffness_noise > 0.5 or self.delay > 0.1 \
                or self.ground > 0.1 or max(self.sensing()) > 1.0:
            raise ValueError("plant option beyond its bound: c <= 1000 N s/m, angle_noise <= 0.2 rad, "
                             "k_noise <= 0.5, delay <= 0.1 s, ground <= 0.1 m, sense_* <= 1")

    @classmethod
    def parse(cls, items: str | list[str] | None) -> Plant:
        """Return the plant of 'NAME=VALUE[,NAME=VALUE...]' items (ValueError naming a bad one)."""
        if isinstance(items, str):
            items = [items]
        kw: dict = {}
        for item in items or []:
            for part in filter(None, (p.strip() for p in item.split(","))):
                name, _, value = part.partition("=")
                if name not in OPTION_FIELDS or not value:
                    raise ValueError(f"--plant {part!r}: expected NAME=VALUE with NAME one of "
                                     f"{', '.join(OPTION_FIELDS)}")
                try:
                    kw[OPTION_FIELDS[name]] = _typed(name, value)
                except ValueError:
                    raise ValueError(f"--plant {part!r}: {value!r} is not a number") from None
        return cls(**kw)

    @classmethod
    def from_options(cls, values: dict) -> Plant:
        """Return the plant of {NAME: value} (the names of ``--plant``; the simulator's ``plant.NAME`` parameters)."""
        bad = set(values) - set(OPTION_FIELDS)
        if bad:
            raise ValueError(f"unknown plant options {sorted(bad)}; known: {', '.join(OPTION_FIELDS)}")
        return cls(**{OPTION_FIELDS[n]: _typed(n, v) for n, v in values.items()})

    def option_values(self) -> dict:
        """Return {NAME: value} of every option (the inverse of from_options)."""
        return {n: getattr(self, f) for n, f in OPTION_FIELDS.items()}

    def sim_parameters(self) -> dict:
        """Return the simulator's ``plant.NAME`` parameters that differ from the model (the inverse of from_sim)."""
        default = Plant().option_values()
        return {f"plant.{n}": v for n, v in self.option_values().items() if v != default[n]}

    @classmethod
    def from_sim(cls, sim_params: dict) -> Plant:
        """Return the plant of a set of simulator parameters (its ``plant.NAME`` entries; others ignored)."""
        return cls.from_options({k[len("plant."):]: v for k, v in sim_params.items() if k.startswith("plant.")})

    @classmethod
    def from_dict(cls, d: dict) -> Plant:
        """Return the plant of a dict written by :meth:`to_dict` (unknown keys are an error)."""
        extra = set(d) - {f.name for f in fields(cls)}
        if extra:
            raise ValueError(f"unknown plant fields: {sorted(extra)}")
        return cls(**d)

    def to_dict(self) -> dict:
        """Return every field (the bag's metadata records this)."""
        return asdict(self)

    def options(self) -> str:
        """Return the non-default options as 'NAME=VALUE,...' ('' for the model itself)."""
        default = Plant()
        return ",".join(f"{n}={_text(getattr(self, f))}" for n, f in OPTION_FIELDS.items()
                        if getattr(self, f) != getattr(default, f))

    @property
    def off(self) -> bool:
        """Return True when the plant is the nominal model (every option at its default)."""
        return replace(self, seed=0) == Plant()

    def engine_settings(self) -> EngineSettings:
        """Return the engine's hopper settings of these options (used when engine is not 'exact')."""
        return EngineSettings(foot_mass=self.foot_mass, mu=self.mu, contact=self.contact, dt=self.dt)

    def prepare(self, nominal: SlipParams) -> None:
        """Build what the first step would otherwise build (an engine plant's compiled model, in this thread)."""
        if self.engine != "exact":
            engine_hopper(self.true_params(nominal), self.engine_settings())

    def sensing(self) -> tuple[float, float, float, float, float]:
        """Return the sensing sigmas (x, vx, y, vy, z)."""
        return (self.sense_x, self.sense_vx, self.sense_y, self.sense_vy, self.sense_z)

    def true_params(self, nominal: SlipParams) -> SlipParams:
        """Return the physical parameters of the true hopper for a nominal model."""
        if (self.damping, self.mass_scale, self.leg_length_scale, self.stiffness_scale) == (0.0, 1.0, 1.0, 1.0):
            return nominal  # the same object: the map's and the engine's caches see the nominal parameters
        return nominal.with_(mass=nominal.mass * self.mass_scale,
                             leg_length=nominal.leg_length * self.leg_length_scale,
                             stiffness=nominal.stiffness * self.stiffness_scale, damping=self.damping)

    def _rng(self, k: int, stream: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, int(k), stream])

    def applied(self, control, k: int, nominal: SlipParams) -> tuple[float, float, float, float]:
        """Return the control the true leg executes at step k: scale error and actuation noise on the command."""
        th, phi, kc, kd = (float(v) for v in control)
        if self.angle_noise > 0 or self.stiffness_noise > 0:
            n = self._rng(k, _ACTUATION).normal(0.0, 1.0, 3)
            th += self.angle_noise * n[0]
            kc *= max(0.05, 1.0 + self.stiffness_noise * n[1])
            kd *= max(0.05, 1.0 + self.stiffness_noise * n[2])
        return th, phi, kc * self.stiffness_scale, kd * self.stiffness_scale

    def ground_height(self, k: int) -> float:
        """Return the ground height (m) under step k's touchdown."""
        if self.ground == 0.0:
            return 0.0
        return float(self._rng(k, _GROUND).uniform(-self.ground, self.ground))

    def step(self, state, control, nominal: SlipParams, k: int) -> StepResult:
        """Return step k of the true hopper from apex state (x, vx, y, vy, z) under the commanded control.

        Heights are above the datum (the nominal ground); with uneven ground the step runs on its own
        ground height and the next apex is returned above the datum again.
        """
        if self.off:
            return step(state, control, nominal)
        s = _state5(state)
        h = self.ground_height(k)
        s[4] -= h
        if self.engine == "exact":
            r = step(s, self.applied(control, k, nominal), self.true_params(nominal))
        else:
            hopper = engine_hopper(self.true_params(nominal), self.engine_settings())
            r = hopper.step(s, self.applied(control, k, nominal))
        if h != 0.0 and r.success:
            apex = r.apex.copy()
            apex[4] += h
            r = replace(r, apex=apex)
        return r

    def sense(self, state, k: int) -> np.ndarray:
        """Return the apex state as sensed at step k (the true one plus sensing noise), in the state's own shape."""
        s = np.asarray(state, dtype=float).copy()
        sig = np.asarray(self.sensing())
        if not np.any(sig > 0):
            return s
        noise = sig * self._rng(k, _SENSING).normal(0.0, 1.0, 5)
        return s + (noise[[1, 4]] if s.shape == (2,) else noise)


def engine_hopper(params: SlipParams, settings: EngineSettings):
    """Return this thread's engine hopper for these parameters (built once: an MJCF compile takes milliseconds)."""
    return _hopper(params, settings, threading.get_ident())


@lru_cache(maxsize=16)
def _hopper(params: SlipParams, settings: EngineSettings, thread: int):
    from .engine import MujocoHopper

    return MujocoHopper(params, settings)


def _typed(name: str, value) -> str | int | float:
    """Return an option's value as its field's type (str, int or float; ValueError when it is none)."""
    if name in _TEXT:
        return str(value)
    return int(value) if name in _INTEGER else float(value)


def _text(value) -> str:
    """Return an option's value as written in 'NAME=VALUE'."""
    return value if isinstance(value, str) else f"{value:g}"


def _state5(state) -> np.ndarray:
    """Return a (vx, z) or (x, vx, y, vy, z) apex state as the 5-vector."""
    s = np.asarray(state, dtype=float).ravel()
    if s.size == 2:
        return np.array([0.0, s[0], 0.0, 0.0, s[1]])
    return s.copy()


def _option(field_name: str) -> str:
    """Return the --plant NAME of a Plant field."""
    return next(n for n, f in OPTION_FIELDS.items() if f == field_name)
