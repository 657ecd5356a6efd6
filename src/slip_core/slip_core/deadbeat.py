"""Deadbeat control (Carver, Cowan, Guckenheimer): solve F(x, u) = x* by Newton with continuation.

2D sagittal law.  With energy conserved in flight and stance, the only way to change the
energy is the stiffness switch at the bottom: dE = 1/2 (k_d - k_c) delta^2.  The law uses
u = (theta, s) with the synergy k_c = k*(1 - s), k_d = k*(1 + s) (k_c + k_d = 2 k*, a
linear synergy in the sense of Carver et al.'s Fig. 4): both energy-adding and
energy-removing perturbations are corrected, and the solution is unique, so it can be
tabulated.  ``compare_parameterisations`` is the evidence for this choice against
u = (theta, k_d) with k_c fixed and the minimum-norm u = (theta, k_c, k_d).

Newton's method with continuation (Carver et al., sec. II E): walk from the reference
(x*, u*) along the segment to the perturbed apex; after a failed Newton solve halve the
increment, after a fast one (<= 3 iterations) grow it by 30 %.  The law g(x) is tabulated
offline on a grid of apex states (``train_deadbeat_law``) and read at run time by linear
interpolation (scipy RegularGridInterpolator); outside its domain the controller falls back
to a stiffness NLQR on a surrogate.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit

from .maps import step_batch
from .params import PAPER_2D, PAPER_THETA0, SlipParams

#: Stiffness bounds of the deadbeat law, N/m: 0.25 k* .. 4 k* (k* = 10 kN/m in the paper).
STIFFNESS_BOUNDS = (2_500.0, 40_000.0)
THETA_BOUNDS = (math.radians(1.0), math.radians(75.0))
NEWTON_TOL = 1e-10
FD_STEP = 1e-6


@dataclass(frozen=True)
class Parameterisation:
    """How the solver's unknowns map to (theta, phi, k_c, k_d)."""

    name: str
    n: int
    to_full: Callable[[np.ndarray, float], np.ndarray]  # (N, n), k* -> (N, 4)
    reference: Callable[[float, float], np.ndarray]  # theta*, k* -> u*


def _synergy(u, k):
    return np.column_stack([u[:, 0], np.zeros(len(u)), k * (1 - u[:, 1]), k * (1 + u[:, 1])])


def _kd_only(u, k):
    return np.column_stack([u[:, 0], np.zeros(len(u)), np.full(len(u), k), k * u[:, 1]])


def _both(u, k):
    return np.column_stack([u[:, 0], np.zeros(len(u)), k * u[:, 1], k * u[:, 2]])


PARAMETERISATIONS = {
    "synergy": Parameterisation("synergy", 2, _synergy, lambda th, k: np.array([th, 0.0])),
    "kd": Parameterisation("kd", 2, _kd_only, lambda th, k: np.array([th, 1.0])),
    "minnorm": Parameterisation("minnorm", 3, _both, lambda th, k: np.array([th, 1.0, 1.0])),
}


@dataclass
class NewtonResult:
    """Outcome of one deadbeat solve."""

    u: np.ndarray | None  # solver unknowns, None when it failed
    control: np.ndarray | None  # (theta, phi, k_c, k_d)
    iterations: int
    continuation_steps: int
    residual: float
    reason: str = ""

    @property
    def ok(self) -> bool:
        """Return True when a correcting control was found."""
        return self.u is not None


def _in_bounds(full: np.ndarray) -> np.ndarray:
    th, kc, kd = full[:, 0], full[:, 2], full[:, 3]
    return ((th >= THETA_BOUNDS[0]) & (th <= THETA_BOUNDS[1]) & (kc >= STIFFNESS_BOUNDS[0])
            & (kc <= STIFFNESS_BOUNDS[1]) & (kd >= STIFFNESS_BOUNDS[0]) & (kd <= STIFFNESS_BOUNDS[1]))


def fd_points(v: np.ndarray, h: float) -> np.ndarray:
    """Return (2n + 1, n) evaluation points for central differences: v, then v +- h e_j for each j."""
    pts = np.tile(v, (2 * v.size + 1, 1))
    for j in range(v.size):
        pts[1 + 2 * j, j] += h
        pts[2 + 2 * j, j] -= h
    return pts


def fd_residual_jac(y: np.ndarray, target: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Return (y0 - target, Jacobian) from outputs y (2n + 1, m) at the fd_points."""
    n = (y.shape[0] - 1) // 2
    jac = np.column_stack([(y[1 + 2 * j] - y[2 + 2 * j]) / (2 * h) for j in range(n)])
    return y[0] - target, jac


def newton_continuation(
    residual_jac: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray | None, np.ndarray | None]],
    x_ref: np.ndarray,
    u_ref: np.ndarray,
    x_target: np.ndarray,
    tol: float = NEWTON_TOL,
    max_iter: int = 8,
    min_increment: float = 1e-3,
    budget: float = math.inf,
) -> tuple[np.ndarray | None, int, int, float, str]:
    """Return (u, newton iterations, continuation steps, residual, reason) solving r(x_target, u) = 0.

    ``residual_jac(x, u)`` returns (r, dr/du) or (None, None) where the map fails.  Continuation
    runs along x_ref -> x_target; the Newton step is the least-squares (minimum-norm) solution.
    """
    t0 = time.perf_counter()
    lam, inc = 0.0, 1.0
    u = np.asarray(u_ref, dtype=float).copy()
    iters = steps = 0
    res = math.nan
    while lam < 1.0:
        if time.perf_counter() - t0 > budget:
            return None, iters, steps, res, "budget exhausted"
        target = min(1.0, lam + inc)
        x = x_ref + target * (x_target - x_ref)
        v = u.copy()
        ok = False
        used = 0
        for _ in range(max_iter):
            r, jac = residual_jac(x, v)
            iters += 1
            used += 1
            if r is None:
                break
            res = float(np.linalg.norm(r))
            if res < tol:
                ok = True
                break
            dv = np.linalg.lstsq(jac, -r, rcond=None)[0]
            v = v + dv
        steps += 1
        if ok:
            lam, u = target, v
            if used <= 4:  # converged within 3 Newton updates: grow the increment
                inc *= 1.3
        else:
            inc *= 0.5
            if inc < min_increment:
                return None, iters, steps, res, f"continuation stalled at {lam:.3f} of the way"
    return u, iters, steps, res, ""


class Deadbeat2D:
    """One-step deadbeat solver of the 2D map to the fixed point x* (vx, z)."""

    def __init__(self, params: SlipParams = PAPER_2D, x_star: np.ndarray | None = None,
                 theta_star: float = PAPER_THETA0, parameterisation: str = "synergy") -> None:
        from .analysis import fixed_point_2d

        self.params = params
        self.theta_star = theta_star
        self.x_star = (fixed_point_2d(params, theta_star, z=1.038 * params.leg_length).state
                       if x_star is None else np.asarray(x_star, dtype=float))
        self.par = PARAMETERISATIONS[parameterisation]
        self.u_star = self.par.reference(theta_star, params.stiffness)

    def residual_jac(self, x: np.ndarray, u: np.ndarray):
        """Return F(x, u) - x* and its Jacobian w.r.t. u (central differences), or (None, None)."""
        us = fd_points(u, FD_STEP)
        full = self.par.to_full(us, self.params.stiffness)
        if not np.all(_in_bounds(full)):
            return None, None
        res = step_batch(np.broadcast_to(x, (len(us), 2)), full, self.params, parallel=False)
        if np.any(res.codes != 0):
            return None, None
        return fd_residual_jac(res.apex_2d, self.x_star, FD_STEP)

    def solve(self, x: np.ndarray, budget: float = math.inf) -> NewtonResult:
        """Return the deadbeat control correcting apex x (vx, z) to x* in one step."""
        x = np.asarray(x, dtype=float)
        if not np.all(np.isfinite(x)):
            return NewtonResult(None, None, 0, 0, math.nan, "non-finite state")
        u, it, st, res, why = newton_continuation(self.residual_jac, self.x_star, self.u_star, x, budget=budget)
        if u is None:
            return NewtonResult(None, None, it, st, res, why)
        full = self.par.to_full(u[None, :], self.params.stiffness)[0]
        return NewtonResult(u, full, it, st, res)


def compare_parameterisations(params: SlipParams = PAPER_2D) -> dict:
    """Return, per parameterisation, how many of the paper's 90 initial conditions admit a law."""
    from .datasets import PAPER_VX, PAPER_Z

    out = {}
    for name in PARAMETERISATIONS:
        db = Deadbeat2D(params, parameterisation=name)
        solved = []
        for vx in PAPER_VX:
            for z in PAPER_Z:
                solved.append(db.solve(np.array([vx, z])).ok)
        out[name] = {"solved": int(np.sum(solved)), "of": len(solved)}
    return out


# ------------------------------------------------------------------------------- offline table
LAW_FORMAT = "slip-deadbeat-law/1"
LAW_NAME_2D = "deadbeat-2d"
GRID_VX = np.round(np.arange(0.25, 5.5001, 0.125), 10)
GRID_Z = np.round(np.arange(0.90, 1.20001, 0.0125), 10)


def _solve_row(args):
    vx, zs, params, par = args
    db = Deadbeat2D(params, parameterisation=par)
    out = np.full((len(zs), 4), np.nan)
    for j, z in enumerate(zs):
        r = db.solve(np.array([vx, z]))
        if r.ok:
            out[j] = r.control
    return out


def tabulate_law_2d(params: SlipParams = PAPER_2D, parameterisation: str = "synergy", progress: bool = True,
                    workers: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (vx grid, z grid, controls (n_vx, n_z, 4)) of the law, NaN where no law exists."""
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    workers = workers or min(2, os.cpu_count() or 1)
    jobs = [(vx, GRID_Z, params, parameterisation) for vx in GRID_VX]
    table = np.empty((len(GRID_VX), len(GRID_Z), 4))
    with ProcessPoolExecutor(max_workers=workers) as ex:
        for i, row in enumerate(tqdm(ex.map(_solve_row, jobs), total=len(jobs), desc="deadbeat law",
                                     unit="row", disable=not progress)):
            table[i] = row
    return GRID_VX.copy(), GRID_Z.copy(), table


def train_deadbeat_law(models_dir: str, model: str = "2d", progress: bool = True) -> dict:
    """Tabulate the deadbeat law, write it to models_dir and the manifest; return its entry."""
    from .files import atomic_write, file_sha256
    from .training import update_manifest

    if model == "3d":
        from .deadbeat3d import train_deadbeat_law_3d

        return train_deadbeat_law_3d(models_dir, progress=progress)
    if model != "2d":
        raise ValueError(f"model must be 2d or 3d, got {model!r}")
    params = PAPER_2D
    db = Deadbeat2D(params)
    t0 = time.perf_counter()
    gvx, gz, table = tabulate_law_2d(params, progress=progress)
    header = {"format": LAW_FORMAT, "kind": "deadbeat-table", "model": "2d", "params": params.to_dict(),
              "x_star": db.x_star.tolist(), "theta_star": db.theta_star, "parameterisation": "synergy",
              "state_names": ["vx", "z"], "stiffness_bounds": list(STIFFNESS_BOUNDS),
              "theta_bounds": list(THETA_BOUNDS), "newton_tol": NEWTON_TOL}
    fname = f"{LAW_NAME_2D}.npz"
    path = os.path.join(models_dir, fname)
    with atomic_write(path) as fh:
        np.savez(fh, header=np.array(json.dumps(header, sort_keys=True)), grid_vx=gvx, grid_z=gz, controls=table)
    solved = int(np.isfinite(table[..., 0]).sum())
    entry = {"file": fname, "sha256": file_sha256(path), "kind": "deadbeat-table", "model": "2d",
             "params": params.to_dict(), "state_names": ["vx", "z"],
             "domain": [[float(gvx[0]), float(gvx[-1])], [float(gz[0]), float(gz[-1])]],
             "grid": [len(gvx), len(gz)], "n_solved": solved, "n_points": int(table[..., 0].size),
             "x_star": db.x_star.tolist(), "parameterisation": "synergy k_c + k_d = 2 k*",
             "stiffness_bounds": list(STIFFNESS_BOUNDS), "fit_seconds": round(time.perf_counter() - t0, 2),
             "bytes": os.path.getsize(path)}
    update_manifest(models_dir, {LAW_NAME_2D: entry}, {}, seed=0)
    return {"name": LAW_NAME_2D, **entry}


@njit(cache=True)
def _bilinear(gx, gz, table, x, z):
    out = np.full(table.shape[2], np.nan)
    nx, nz = gx.shape[0], gz.shape[0]
    if not (gx[0] <= x <= gx[nx - 1] and gz[0] <= z <= gz[nz - 1]):
        return out
    i = min(max(np.searchsorted(gx, x) - 1, 0), nx - 2)
    j = min(max(np.searchsorted(gz, z) - 1, 0), nz - 2)
    tx = (x - gx[i]) / (gx[i + 1] - gx[i])
    tz = (z - gz[j]) / (gz[j + 1] - gz[j])
    for k in range(table.shape[2]):
        out[k] = ((1 - tx) * (1 - tz) * table[i, j, k] + tx * (1 - tz) * table[i + 1, j, k]
                  + (1 - tx) * tz * table[i, j + 1, k] + tx * tz * table[i + 1, j + 1, k])
    return out


@dataclass
class DeadbeatLaw:
    """A tabulated deadbeat law g(x) read by interpolation."""

    grid_vx: np.ndarray
    grid_z: np.ndarray
    controls: np.ndarray
    header: dict

    def __post_init__(self) -> None:
        self.controls = np.ascontiguousarray(self.controls, dtype=float)

    def __call__(self, state: np.ndarray) -> np.ndarray | None:
        """Return (theta, phi, k_c, k_d) for the apex state (vx, z), or None outside the domain.

        Bilinear interpolation on the regular grid (the same numbers as scipy's
        RegularGridInterpolator(method='linear'), checked in the tests) without its per-call overhead.
        """
        s = np.asarray(state, dtype=float).ravel()
        if s.size != 2 or not np.all(np.isfinite(s)):
            return None
        u = _bilinear(self.grid_vx, self.grid_z, self.controls, float(s[0]), float(s[1]))
        return None if not np.all(np.isfinite(u)) else u


def load_law(name: str, models_dir: str, params: SlipParams | None = None) -> DeadbeatLaw:
    """Return the tabulated law from models_dir, verified against the manifest (no pickle)."""
    from .files import file_sha256
    from .surrogates import ModelFileError
    from .training import read_manifest

    m = read_manifest(models_dir)
    e = m["models"].get(name)
    if e is None or e.get("kind") != "deadbeat-table":
        raise ModelFileError(f"no deadbeat law {name!r} in {models_dir} (run `slip train --deadbeat`)")
    path = os.path.join(models_dir, e["file"])
    if not os.path.isfile(path):
        raise ModelFileError(f"model file {path} is missing")
    got = file_sha256(path)
    if got != e["sha256"]:
        raise ModelFileError(f"model file {e['file']}: sha256 {got[:12]}... does not match the manifest "
                             f"(file altered or replaced)")
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(str(z["header"]))
            arrays = {k: np.array(z[k]) for k in z.files if k != "header"}
    except Exception as err:  # noqa: BLE001
        raise ModelFileError(f"model file {e['file']}: not a deadbeat law ({err})") from None
    if header.get("format") != LAW_FORMAT:
        raise ModelFileError(f"model file {e['file']}: format {header.get('format')!r}, expected {LAW_FORMAT!r}")
    if params is not None and not SlipParams.from_dict(header["params"]).matches(params):
        raise ModelFileError(f"model file {e['file']}: trained for other physical parameters")
    return DeadbeatLaw(arrays["grid_vx"], arrays["grid_z"], arrays["controls"], header)


class DeadbeatController:
    """Reads the tabulated law; outside its domain falls back to a stiffness NLQR (nlqr-nn-kd)."""

    name = "deadbeat"

    def __init__(self, law: DeadbeatLaw, fallback, params: SlipParams) -> None:
        self.law, self.fallback, self.params = law, fallback, params
        self.x_star = np.asarray(law.header["x_star"])

    @classmethod
    def from_dir(cls, models_dir: str, params: SlipParams, enforce_touchdown: bool = True) -> DeadbeatController:
        """Return the controller with its law and fallback loaded from models_dir."""
        from .controllers import make_controller

        fb = make_controller("nlqr-nn-kd", models_dir, params, enforce_touchdown=enforce_touchdown)
        return cls(load_law(LAW_NAME_2D, models_dir, params), fb, params)

    def reset(self) -> None:
        """Reset the fallback's warm start."""
        self.fallback.reset()

    def solve(self, state, budget: float = math.inf):
        """Return the law's command, or the NLQR fallback (with the reason) outside its domain."""
        from dataclasses import replace

        from .controllers import Command

        t0 = time.perf_counter()
        u = self.law(state)
        if u is None:
            c = self.fallback.solve(state, budget)
            dt = time.perf_counter() - t0
            return replace(c, controller=self.name, solve_time=dt, met_budget=dt <= budget, fallback=True,
                           reason="state outside the deadbeat law's domain")
        dt = time.perf_counter() - t0
        return Command(float(u[0]), float(u[1]), float(u[2]), float(u[3]), self.name, self.x_star.copy(), 0.0, dt,
                       dt <= budget)
