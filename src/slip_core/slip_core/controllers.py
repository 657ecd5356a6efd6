"""Step-to-step controllers: apex state -> touchdown command, within a solve budget.

Every controller answers ``solve(state, budget_s)`` with a :class:`Command`: the control, the
predicted next apex and one-step cost, the solve time, whether the budget was met, and whether
the answer is the controller's declared fallback (with the reason).  It never raises for a
bad state: NaN or out-of-domain states get the fallback law.

- ``dlqr``: one-step LQR on the map linearised at the fixed point (Bhounsule et al. 3.2.1).
- ``nlqr-<model>``: one-step NLQR (eq. 5) on a surrogate; ``nlqr-exact`` on the exact map.
  The solver evaluates a batch of candidate controls in one model call, then zooms: each
  stage re-grids the neighbourhood of the best candidate (one cell either side) with the same
  number of points, so the resolution shrinks geometrically while the time stays fixed and
  predictable; the previous step's answer is added as a candidate (warm start).  A narrow
  feasible window of the exact map (0.6 deg at (1.0, 0.95)) is found because the first grid is
  finer than it.
- ``deadbeat``: reads the offline law of :mod:`slip_core.deadbeat` (interpolation), falling
  back to a stiffness NLQR outside the law's domain.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .analysis import fixed_point_2d, linearize_2d
from .maps import expand_controls, step_batch
from .params import PAPER_THETA0, ControlBounds, RegulatorWeights, SlipParams


@dataclass(frozen=True)
class Command:
    """A controller's answer for one step (SI units; times in s)."""

    touchdown_angle: float
    azimuth: float
    stiffness_compression: float
    stiffness_decompression: float
    controller: str
    predicted_state: np.ndarray
    predicted_cost: float
    solve_time: float
    met_budget: bool
    fallback: bool = False
    reason: str = ""

    def control(self) -> tuple[float, float, float, float]:
        """Return (theta, phi, k_c, k_d)."""
        return (self.touchdown_angle, self.azimuth, self.stiffness_compression, self.stiffness_decompression)


@dataclass(frozen=True)
class Regulator:
    """The one-step regulator problem: target x0, reference u0, weights and control bounds."""

    params: SlipParams
    x0: np.ndarray  # (vx, z) fixed point
    control_names: tuple[str, ...]
    u0: np.ndarray
    bounds: np.ndarray  # (n_u, 2)
    weights: RegulatorWeights = field(default_factory=RegulatorWeights)
    #: Restrict theta to l0 cos(theta) <= z (the leg must reach the ground). The paper's
    #: optimiser had only the box bounds; ``slip eval --bounds-only`` reproduces that.
    enforce_touchdown: bool = True

    def __post_init__(self) -> None:
        # derived once: the cost is evaluated thousands of times per second
        scale = np.array([self.params.stiffness if n.startswith("stiffness") else 1.0 for n in self.control_names])
        object.__setattr__(self, "u_scale", scale)
        object.__setattr__(self, "_q", np.asarray(self.weights.state, dtype=float))
        object.__setattr__(self, "_r", np.resize(np.asarray(self.weights.control, dtype=float),
                                                 len(self.control_names)) / scale**2)

    def cost(self, x_next: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Return the one-step costs (N,) of predicted next states (N, 2) and controls (N, n_u).

        J = dx' Q dx + du' R du with du in scaled units (rad, k / k_nominal); R repeats its last
        entry for extra controls.
        """
        dx = x_next - self.x0
        du = u - self.u0
        return (dx * dx) @ self._q + (du * du) @ self._r

    def bounds_for(self, z: float) -> np.ndarray | None:
        """Return the control box for an apex at height z (m), touchdown limit applied; None if empty."""
        b = self.bounds.copy()
        if self.enforce_touchdown and "touchdown_angle" in self.control_names:
            i = self.control_names.index("touchdown_angle")
            ratio = min(1.0, float(z) / self.params.leg_length)
            b[i, 0] = max(b[i, 0], math.acos(ratio) + 1e-9)
            if b[i, 0] > b[i, 1]:
                return None
        return b

    def full(self, u: np.ndarray) -> np.ndarray:
        """Return (N, 4) full controls for (N, n_u) controls."""
        return expand_controls(u, self.control_names, self.params)

    def command(self, name: str, u: np.ndarray, x_pred: np.ndarray, cost: float, t0: float, budget: float,
                fallback: bool = False, reason: str = "") -> Command:
        """Return a Command for control u with the solve time measured from t0."""
        f = self.full(np.asarray(u, dtype=float)[None, :])[0]
        dt = time.perf_counter() - t0
        return Command(float(f[0]), float(f[1]), float(f[2]), float(f[3]), name, np.asarray(x_pred, dtype=float),
                       float(cost), dt, dt <= budget, fallback, reason)


def paper_regulator(params: SlipParams, control_names: tuple[str, ...] = ("touchdown_angle",),
                    bounds: ControlBounds | None = None, theta0: float = PAPER_THETA0,
                    enforce_touchdown: bool = True) -> Regulator:
    """Return the paper's regulator: fixed point at theta0 (z held at 1.038 l0), Q = diag(1, 100), R = 0.1."""
    fp = fixed_point_2d(params, theta0, z=1.038 * params.leg_length)
    b = bounds or ControlBounds()
    u0 = np.array([theta0 if n == "touchdown_angle" else (0.0 if n == "azimuth" else params.stiffness)
                   for n in control_names])
    return Regulator(params, fp.state, tuple(control_names), u0, b.for_names(tuple(control_names)),
                     enforce_touchdown=enforce_touchdown)



def _valid_state(state, size: int = 2) -> np.ndarray | None:
    s = np.asarray(state, dtype=float).ravel()
    if s.size != size or not np.all(np.isfinite(s)) or s[-1] <= 0:
        return None
    return s


# --------------------------------------------------------------------------------------------- DLQR
class DLQR:
    """One-step discrete LQR on the linearised exact map, clipped to the bounds."""

    def __init__(self, reg: Regulator, name: str = "dlqr") -> None:
        self.reg, self.name = reg, name
        lin = linearize_2d(reg.params, reg.x0, reg.u0, reg.control_names)
        self.A, self.B = lin.A, lin.B
        q = np.diag(reg.weights.state)
        s = reg.u_scale
        r = np.diag(np.resize(np.asarray(reg.weights.control), len(s)) / s**2)
        # minimise (A dx + B du)' Q (A dx + B du) + du' R du  ->  du = -K dx
        self.K = np.linalg.solve(self.B.T @ q @ self.B + r, self.B.T @ q @ self.A)

    def reset(self) -> None:
        """Forget warm-start state (DLQR has none)."""

    def solve(self, state, budget: float = math.inf) -> Command:
        """Return the clipped LQR command for the apex state (vx, z)."""
        t0 = time.perf_counter()
        reg = self.reg
        s = _valid_state(state)
        if s is None:
            return reg.command(self.name, reg.u0, reg.x0, math.nan, t0, budget, True, "non-finite or invalid state")
        dx = s - reg.x0
        u = np.clip(reg.u0 - self.K @ dx, reg.bounds[:, 0], reg.bounds[:, 1])
        x_pred = reg.x0 + self.A @ dx + self.B @ (u - reg.u0)
        cost = float(reg.cost(x_pred[None, :], u[None, :])[0])
        return reg.command(self.name, u, x_pred, cost, t0, budget)


# --------------------------------------------------------------------------------------------- NLQR
@dataclass(frozen=True)
class ZoomSearch:
    """Batched grid search with zoom refinement over a box of controls.

    ``points[k]`` candidates per control dimension at stage k; after each stage the box shrinks
    to one cell either side of the best candidate.  The first grid sets robustness (it must be
    finer than the narrowest feasible window), the later ones only resolution.
    """

    points: tuple[int, ...] = (128, 32, 32)

    def run(self, evaluate, reg: Regulator, t0: float, budget: float, warm: np.ndarray | None,
            bounds: np.ndarray | None = None):
        """Return (u, x_pred, cost, stages_done) minimising reg.cost over evaluate's predictions."""
        box = reg.bounds if bounds is None else bounds
        lo, hi = box[:, 0].copy(), box[:, 1].copy()
        if warm is not None and not (np.all(warm >= lo) and np.all(warm <= hi)):
            warm = None
        nu = lo.size
        best_u, best_x, best_j = None, None, math.inf
        done = 0
        for stage, n in enumerate(self.points):
            if nu == 1:
                grid = np.linspace(lo[0], hi[0], n)[:, None]
            else:
                axes = [np.linspace(lo[i], hi[i], n) for i in range(nu)]
                grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, nu)
            if stage == 0 and warm is not None:
                grid = np.vstack([grid, warm[None, :]])
            x_next, feasible = evaluate(grid)
            j = reg.cost(x_next, grid)
            j[~feasible] = math.inf
            k = int(np.argmin(j))
            if j[k] < best_j:
                best_u, best_x, best_j = grid[k].copy(), x_next[k].copy(), float(j[k])
            done += 1
            if best_u is None or not math.isfinite(best_j):
                break  # nothing feasible: zooming cannot help
            elapsed = time.perf_counter() - t0
            if elapsed * (stage + 2) / (stage + 1) > budget:
                break  # one more stage would likely overrun the budget: keep the best so far
            cell = (hi - lo) / (n - 1)
            lo = np.maximum(box[:, 0], best_u - cell)
            hi = np.minimum(box[:, 1], best_u + cell)
        return best_u, best_x, best_j, done


class NLQR:
    """One-step NLQR on a model of the step map (a surrogate or the exact map)."""

    def __init__(self, reg: Regulator, name: str, predict, domain_check, search: ZoomSearch,
                 fallback=None, state_size: int = 2) -> None:
        self.reg, self.name, self.search = reg, name, search
        self.state_size = state_size
        self._predict = predict  # (state (2,), controls (N, n_u)) -> (x_next (N, 2), feasible (N,))
        self._in_domain = domain_check
        self.fallback = fallback or DLQR(reg)
        self._warm: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the warm start."""
        self._warm = None

    def _fallback(self, state, t0: float, budget: float, reason: str) -> Command:
        c = self.fallback.solve(state, budget)
        dt = time.perf_counter() - t0
        return replace(c, controller=self.name, solve_time=dt, met_budget=dt <= budget, fallback=True, reason=reason)

    def solve(self, state, budget: float = math.inf) -> Command:
        """Return the NLQR command for the apex state (vx, z), or the declared fallback (DLQR)."""
        t0 = time.perf_counter()
        s = _valid_state(state, self.state_size)
        if s is None:
            return self._fallback(state, t0, budget, "non-finite or invalid state")
        if not self._in_domain(s):
            return self._fallback(s, t0, budget, "state outside the model's training domain")
        box = self.reg.bounds_for(s[-1])
        if box is None:
            return self._fallback(s, t0, budget, "no touchdown angle reaches the ground from this apex")
        u, x_pred, j, done = self.search.run(lambda grid: self._predict(s, grid), self.reg, t0, budget, self._warm,
                                             box)
        if u is None or not math.isfinite(j):
            return self._fallback(s, t0, budget, "no feasible control found")
        self._warm = u
        n = len(self.search.points)
        reason = f"budget: best of {done} of {n} search stages" if done < n else ""
        return self.reg.command(self.name, u, x_pred, j, t0, budget, reason=reason)


class ConstantControl:
    """A declared fallback that always answers the same control (e.g. the reference gait's)."""

    def __init__(self, control, x_pred, name: str = "reference") -> None:
        self.u = tuple(float(v) for v in control)
        self.x_pred = np.asarray(x_pred, dtype=float)
        self.name = name

    def reset(self) -> None:
        """Nothing to forget."""

    def solve(self, state, budget: float = math.inf) -> Command:
        """Return the constant control."""
        return Command(*self.u, self.name, self.x_pred, math.nan, 0.0, True, True, "reference control")


def surrogate_predictor_3d(model, lane: list[float]):
    """Return predict(apex (x, vx, y, vy, z), controls) -> ((vx, y - lane, vy, z) next, feasible) for a 3D surrogate."""

    def predict(state, controls):
        out = model.predict_controls(state[[1, 3, 4]], controls)  # (dx, vx, dy, vy, z)
        nxt = np.column_stack([out[:, 1], state[2] + out[:, 2] - lane[0], out[:, 3], out[:, 4]])
        return nxt, np.all(np.isfinite(nxt), axis=1)

    return predict


#: 3D NLQR weights on (vx, y, vy, z): the paper's 1 and 100 per unit of speed and of length.
Q_3D = (1.0, 100.0, 1.0, 100.0)
#: Four controls: 8^4 candidates, then 3 x 5^4.
SURROGATE_SEARCH_4U = ZoomSearch(points=(8, 5, 5, 5))


def sprinter_nlqr(model, name: str) -> NLQR:
    """Return the one-step NLQR of the 3D model on a 3D surrogate (controls theta, phi, k_c, k_d)."""
    from .analysis import fit_sprinter_gait

    g = fit_sprinter_gait()
    names = ("touchdown_angle", "azimuth", "stiffness_compression", "stiffness_decompression")
    dom = model.domain
    bounds = np.array([dom[3], dom[4], dom[5], dom[6]])  # the controls' training box
    reg = Regulator(g.params, np.array([g.apex_speed, 0.0, 0.0, g.apex_height]), names, np.array(g.control()),
                    bounds, RegulatorWeights(state=Q_3D, control=(0.1,)))
    lane = [0.0]
    ctl = NLQR(reg, name, surrogate_predictor_3d(model, lane),
               lambda s: model.in_domain(s[[1, 3, 4]], margin=0.05), SURROGATE_SEARCH_4U,
               fallback=ConstantControl(g.control(), reg.x0), state_size=5)
    ctl.model, ctl.lane = model, lane

    def set_lane(y: float) -> None:
        lane[0] = float(y)

    ctl.set_lane = set_lane
    return ctl


def surrogate_predictor(model):
    """Return predict(state, controls) -> (x_next, feasible) for a surrogate (always feasible)."""

    def predict(state, controls):
        x = model.predict_controls(state, controls)
        return x, np.all(np.isfinite(x), axis=1)

    return predict


def exact_predictor(reg: Regulator):
    """Return predict(state, controls) -> (x_next, success) on the exact map (serial batch)."""
    params = reg.params

    def predict(state, controls):
        n = controls.shape[0]
        states = np.broadcast_to(state, (n, 2))
        res = step_batch(states, reg.full(controls), params, parallel=False)
        return res.apex_2d, res.codes == 0

    return predict


#: Surrogate NLQR: 128 candidates (0.43 deg apart), then 2 x 32: resolution ~0.002 deg.
SURROGATE_SEARCH = ZoomSearch(points=(128, 32, 32))
#: Two controls (theta, k_d): 16 x 16, then 4 x (8 x 8): ~0.03 deg and ~7 N/m.
SURROGATE_SEARCH_2U = ZoomSearch(points=(16, 8, 8, 8, 8))
#: Exact NLQR: 160 candidates first (0.35 deg apart, finer than the narrowest feasible window,
#: 0.6 deg at (1.0, 0.95)), then 3 x 16: resolution ~1e-3 deg.
EXACT_SEARCH = ZoomSearch(points=(160, 16, 16, 16))

CONTROLLER_NAMES = ("dlqr", "nlqr-p2", "nlqr-gp", "nlqr-nn", "nlqr-exact", "deadbeat",
                    "nlqr-p2-kd", "nlqr-gp-kd", "nlqr-nn-kd")
CONTROLLER_NAMES_3D = ("deadbeat", "nlqr-p2-3d", "nlqr-nn-3d")


def make_controller(name: str, models_dir: str, params: SlipParams, stall: float = 0.0,
                    enforce_touchdown: bool = True, model: str = "2d"):
    """Return the named controller, loading (and verifying) its model from models_dir.

    ``stall`` (s) is a test hook: the controller sleeps that long in every solve.
    ``enforce_touchdown=False`` gives the paper's box-only constraint set.
    """
    from .training import load_model

    def reg_for(params, names=("touchdown_angle",)):
        return paper_regulator(params, names, enforce_touchdown=enforce_touchdown)

    if model == "3d":
        from .params import SPRINTER_3D

        if name == "deadbeat":
            from .deadbeat3d import DeadbeatController3D

            ctl = DeadbeatController3D.from_dir(models_dir)
        elif name in ("nlqr-p2-3d", "nlqr-nn-3d"):
            ctl = sprinter_nlqr(load_model(name[len("nlqr-"):], models_dir, SPRINTER_3D), name)
        else:
            raise ValueError(f"the 3D model runs deadbeat, nlqr-p2-3d or nlqr-nn-3d, not {name!r}")
    elif name == "dlqr":
        ctl = DLQR(reg_for(params))
    elif name == "nlqr-exact":
        reg = reg_for(params)
        ctl = NLQR(reg, name, exact_predictor(reg), lambda s: True, EXACT_SEARCH)
    elif name == "deadbeat":
        from .deadbeat import DeadbeatController

        ctl = DeadbeatController.from_dir(models_dir, params, enforce_touchdown=enforce_touchdown)
    elif name.startswith("nlqr-"):
        model_name = name[len("nlqr-"):]
        model = load_model(model_name, models_dir, params)
        if model.state_names != ("vx", "z"):
            raise ValueError(f"model {model_name} is not a 2D (vx, z) model")
        reg = reg_for(params, model.control_names)
        search = SURROGATE_SEARCH if len(model.control_names) == 1 else SURROGATE_SEARCH_2U
        ctl = NLQR(reg, name, surrogate_predictor(model), lambda s: model.in_domain(s, margin=0.1), search,
                   fallback=DLQR(reg_for(params)))
        ctl.model = model
    else:
        raise ValueError(f"unknown controller {name!r}; known: {', '.join(CONTROLLER_NAMES)}")
    if stall > 0:
        return Stalling(ctl, stall)
    return ctl


class Stalling:
    """Test hook: wraps a controller and sleeps ``stall`` seconds inside every solve."""

    def __init__(self, inner, stall: float) -> None:
        self.inner, self.stall, self.name = inner, stall, inner.name

    def reset(self) -> None:
        """Reset the wrapped controller."""
        self.inner.reset()

    def solve(self, state, budget: float = math.inf) -> Command:
        """Sleep, then solve (the command is late by construction)."""
        t0 = time.perf_counter()
        time.sleep(self.stall)
        c = self.inner.solve(state, budget)
        dt = time.perf_counter() - t0
        return replace(c, solve_time=dt, met_budget=dt <= budget)
