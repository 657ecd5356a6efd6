"""Deadbeat laws as files: the 2D table (bilinear interpolation), the 3D first-step polynomial, and the
stored solutions of the 3D law's other branches (nearest-neighbour warm starts).

The laws are tabulated offline (``slip_core.learning.laws``) and read here, through the manifest's
checked load, with no pickle and no solver: the run-time path only interpolates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..physics.params import SlipParams
from .manifest import ModelFileError, checked_npz
from .schemas import BRANCHES_FORMAT_3D, LAW_FORMAT_2D
from .schemas import LAW_FORMAT_3D as _LAW_FORMAT_3D

LAW_FORMAT = LAW_FORMAT_2D
LAW_NAME_2D = "deadbeat-2d"
LAW_KIND_2D = "deadbeat-table"
LAW_NAME_3D = "deadbeat-3d"
LAW_FORMAT_3D = _LAW_FORMAT_3D
LAW_KIND_3D = "deadbeat-poly"
#: Inputs of the 3D run-time law: deviation from the reference apex, in-line position dropped (path criteria).
LAW_INPUTS = ("vx", "y", "vy", "z")
#: The box where the E1s path law exists (probed along each axis: |y| > ~0.05 m and lower apexes have
#: no two-step correction at the sprinter gait, whose apex is only 2.4 cm above touchdown height).
LAW_BOX = np.array([[-0.3, 0.3], [-0.04, 0.04], [-0.3, 0.3], [-0.003, 0.02]])  # m/s, m, m/s, m
LAW_DEGREE = 3
#: The stored solutions of the 3D path law's other branches (``slip train --deadbeat-branches``).
BRANCHES_NAME_3D = "deadbeat-3d-branches"
BRANCHES_KIND_3D = "deadbeat-branches"
#: The box the other branches are tabulated over, and the 3D push evaluation draws from: wider than LAW_BOX
#: on every side, into the apexes where the local branch has no two-step law (m/s, m, m/s, m).
BRANCH_BOX = np.array([[-0.5, 0.5], [-0.1, 0.1], [-0.5, 0.5], [-0.01, 0.03]])


@njit(cache=True, nogil=True)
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
    """Return the tabulated 2D law from models_dir, verified against the manifest (no pickle)."""
    e, header, arrays = checked_npz(models_dir, name, (LAW_KIND_2D,), LAW_FORMAT, "a deadbeat law",
                                    "(run `slip train --deadbeat`)")
    if params is not None and not SlipParams.from_dict(header["params"]).matches(params):
        raise ModelFileError(f"model file {e['file']}: trained for other physical parameters")
    try:
        return DeadbeatLaw(arrays["grid_vx"], arrays["grid_z"], arrays["controls"], header)
    except (KeyError, TypeError, ValueError) as err:
        raise ModelFileError(f"model file {e['file']}: not a deadbeat law ({type(err).__name__}: {err})") from None


@dataclass
class DeadbeatLaw3D:
    """The fitted first-step policy u = g(x - x*) of the 3D path law (cubic polynomial)."""

    powers: np.ndarray
    coef: np.ndarray
    scale: np.ndarray
    u_star: np.ndarray
    span: np.ndarray
    box: np.ndarray
    x_star: np.ndarray

    def schedule(self, state: np.ndarray, lane_y: float = 0.0, clamp: bool = False) -> np.ndarray | None:
        """Return the fitted two-step schedule (2, 4) for the apex (x, vx, y, vy, z), None outside the box.

        With ``clamp`` an apex outside the box gets the schedule of the nearest point of the box (a
        starting guess for Newton, not a law).
        """
        s = np.asarray(state, dtype=float).ravel()
        if s.size != 5 or not np.all(np.isfinite(s)):
            return None
        d = np.array([s[1] - self.x_star[1], s[2] - lane_y, s[3], s[4] - self.x_star[4]])
        if clamp:
            d = np.clip(d, self.box[:, 0], self.box[:, 1])
        elif np.any(d < self.box[:, 0]) or np.any(d > self.box[:, 1]):
            return None
        z = d / self.span
        phi = np.prod(z[None, :] ** self.powers, axis=1)
        return (self.u_star + (phi @ self.coef) * self.scale).reshape(2, 4)

    def __call__(self, state: np.ndarray, lane_y: float = 0.0) -> np.ndarray | None:
        """Return the first-step policy (theta, phi, k_c, k_d) for the apex, or None outside the box."""
        sch = self.schedule(state, lane_y)
        return None if sch is None else sch[0]


def load_law_3d(models_dir: str, name: str = LAW_NAME_3D) -> DeadbeatLaw3D:
    """Return the 3D law from models_dir, verified against the manifest (no pickle)."""
    e, h, raw = checked_npz(models_dir, name, (LAW_KIND_3D,), LAW_FORMAT_3D, "a 3D deadbeat law",
                            "(run `slip train --deadbeat --model 3d`)")
    try:
        a = {k: np.asarray(raw[k], dtype=float) for k in ("powers", "coef", "scale", "u_star", "span")}
        return DeadbeatLaw3D(a["powers"], a["coef"], a["scale"], a["u_star"], a["span"], np.asarray(h["box"]),
                             np.asarray(h["x_star"]))
    except (KeyError, TypeError, ValueError) as err:
        raise ModelFileError(f"model file {e['file']}: not a 3D deadbeat law ({type(err).__name__}: {err})") from None


@dataclass
class BranchTable3D:
    """Stored two-step solutions of the 3D path law's branches other than the local one, for warm starts.

    Row i is a solved apex, as its deviation from the reference (vx, y, vy, z; m/s, m, m/s, m), its
    exact two-step schedule (2, 4), its branch number (1, 2, ...; 0 is the local branch, the law's) and
    the Jacobian of the law's residual in the scaled free controls there (for the chord method).
    """

    deltas: np.ndarray  # (M, 4)
    schedules: np.ndarray  # (M, 2, 4)
    branch: np.ndarray  # (M,) int
    jacobians: np.ndarray  # (M, targets, free controls)
    box: np.ndarray  # (4, 2): the tabulated box; distances are scaled by its spans
    x_star: np.ndarray

    @property
    def branches(self) -> tuple[int, ...]:
        """Return the branch numbers the table holds, in order."""
        return tuple(int(b) for b in np.unique(self.branch))

    def offset(self, state: np.ndarray, lane_y: float = 0.0) -> np.ndarray:
        """Return the apex (x, vx, y, vy, z) as the table's deviation (vx, y, vy, z) from the reference."""
        s = np.asarray(state, dtype=float).ravel()
        return np.array([s[1] - self.x_star[1], s[2] - lane_y, s[3], s[4] - self.x_star[4]])

    def nearest(self, state: np.ndarray, branch: int, lane_y: float = 0.0,
                radius: float = math.inf) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Return (schedule (2, 4), Jacobian, scaled distance) of the branch's stored solution nearest the apex.

        None when the branch has no stored solution within ``radius`` (distance in units of the box's spans).
        """
        rows = np.flatnonzero(self.branch == branch)
        s = np.asarray(state, dtype=float).ravel()
        if rows.size == 0 or s.size != 5 or not np.all(np.isfinite(s)):
            return None
        d = np.linalg.norm((self.deltas[rows] - self.offset(s, lane_y)) / (self.box[:, 1] - self.box[:, 0]), axis=1)
        k = int(np.argmin(d))
        i = rows[k]
        return (self.schedules[i].copy(), self.jacobians[i].copy(), float(d[k])) if d[k] <= radius else None


def load_branch_table_3d(models_dir: str, name: str = BRANCHES_NAME_3D) -> BranchTable3D:
    """Return the 3D law's other branches from models_dir, verified against the manifest (no pickle)."""
    e, h, raw = checked_npz(models_dir, name, (BRANCHES_KIND_3D,), BRANCHES_FORMAT_3D,
                            "a table of the 3D law's branches", "(run `slip train --deadbeat-branches`)")
    try:
        deltas = np.asarray(raw["deltas"], dtype=float)
        schedules = np.asarray(raw["schedules"], dtype=float)
        branch = np.asarray(raw["branch"], dtype=np.int64)
        jacobians = np.asarray(raw["jacobians"], dtype=float)
        m = len(deltas)
        if deltas.ndim != 2 or deltas.shape[1] != 4 or schedules.shape != (m, 2, 4) or branch.shape != (m,) \
                or jacobians.ndim != 3 or jacobians.shape[0] != m \
                or not all(np.all(np.isfinite(a)) for a in (deltas, schedules, jacobians)):
            raise ValueError("expected deltas (M, 4), schedules (M, 2, 4), branch (M,) and jacobians (M, r, f), "
                             "all finite")
        return BranchTable3D(deltas, schedules, branch, jacobians, np.asarray(h["box"], dtype=float),
                             np.asarray(h["x_star"], dtype=float))
    except (KeyError, TypeError, ValueError) as err:
        raise ModelFileError(f"model file {e['file']}: not a branch table ({type(err).__name__}: {err})") from None
