"""Finite differences (central, and forward where half the rows will do): evaluation points and the residual/Jacobian
they give."""

from __future__ import annotations

import numpy as np

#: Central-difference step of the Newton Jacobians (deadbeat solvers), in the solvers' scaled units.
FD_STEP = 1e-6


def fd_points(v: np.ndarray, h: float = FD_STEP) -> np.ndarray:
    """Return (2n + 1, n) evaluation points for central differences: v, then v +- h e_j for each j."""
    pts = np.tile(v, (2 * v.size + 1, 1))
    for j in range(v.size):
        pts[1 + 2 * j, j] += h
        pts[2 + 2 * j, j] -= h
    return pts


def fd_residual_jac(y: np.ndarray, target: np.ndarray, h: float = FD_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Return (y0 - target, Jacobian) from outputs y (2n + 1, m) at the fd_points."""
    n = (y.shape[0] - 1) // 2
    jac = np.column_stack([(y[1 + 2 * j] - y[2 + 2 * j]) / (2 * h) for j in range(n)])
    return y[0] - target, jac


def fd_forward_points(v: np.ndarray, h: float = FD_STEP) -> np.ndarray:
    """Return (n + 1, n) evaluation points for forward differences: v, then v + h e_j for each j."""
    pts = np.tile(v, (v.size + 1, 1))
    pts[1:] += h * np.eye(v.size)
    return pts


def fd_forward_residual_jac(y: np.ndarray, target: np.ndarray, h: float = FD_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Return (y0 - target, Jacobian) from outputs y (n + 1, m) at the fd_forward_points (error O(h), not O(h^2))."""
    return y[0] - target, ((y[1:] - y[0]) / h).T
