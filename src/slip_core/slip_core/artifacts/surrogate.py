"""Surrogate step maps x_{i+1} ~ F(x_i, u_i): P2, GP and NN evaluated from plain arrays.

A surrogate is fitted with scikit-learn (``slip_core.learning.estimators``) and exported to plain arrays: the
model file is an ``.npz`` read with ``allow_pickle=False`` plus a JSON header, so loading a
model never executes code from the file.  Prediction evaluates the fitted model from those
arrays (polynomial features times coefficients; the GP posterior mean k(x, X) alpha; the MLP's
forward pass, its activations in float32); ``tests/test_surrogates.py`` checks it against scikit-learn's own
``predict`` (the MLP's within ``Surrogate.nn_error_bound``).

Inputs are the state columns then the control columns (names in ``input_names``), standardised
with the training mean and scale; each output is its own model, as in the paper.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numba import njit

from ..physics.params import SlipParams
from .files import atomic_write, file_sha256
from .manifest import ModelFileError, checked_npz, read_npz
from .schemas import SURROGATE_FORMAT

FORMAT = SURROGATE_FORMAT
KINDS = ("p2", "gp", "nn")


@njit(cache=True, nogil=True)
def _gp_mean(z, xt, alpha, inv_ls, amp, const):
    """Posterior mean of one GP output at standardised inputs z (N, d)."""
    n, d = z.shape
    m = xt.shape[0]
    out = np.empty(n)
    for i in range(n):
        acc = 0.0
        for j in range(m):
            r2 = 0.0
            for k in range(d):
                t = (z[i, k] - xt[j, k]) * inv_ls[k]
                r2 += t * t
            acc += (amp * math.exp(-0.5 * r2) + const) * alpha[j]
        out[i] = acc
    return out


@njit(cache=True, nogil=True)
def _standardise(state, controls, x_mean, x_scale):
    n, nu = controls.shape
    ns = state.shape[0]
    z = np.empty((n, ns + nu))
    for i in range(n):
        for k in range(ns):
            z[i, k] = (state[k] - x_mean[k]) / x_scale[k]
        for k in range(nu):
            z[i, ns + k] = (controls[i, k] - x_mean[ns + k]) / x_scale[ns + k]
    return z


@njit(cache=True, nogil=True)
def _p2_kernel(z, coef, intercept, y_mean, y_scale):
    n, d = z.shape
    n_out = coef.shape[0]
    out = np.empty((n, n_out))
    for i in range(n):
        for o in range(n_out):
            acc = coef[o, 0] + intercept[o]
            for a in range(d):
                acc += coef[o, 1 + a] * z[i, a]
            c = 1 + d
            for a in range(d):
                for b in range(a, d):
                    acc += coef[o, c] * z[i, a] * z[i, b]
                    c += 1
            out[i, o] = acc * y_scale[o] + y_mean[o]
    return out


@njit(cache=True, nogil=True)
def _nn_hidden(z, w, b):
    """Return the hidden pre-activations (N, n_out * h), summed in float64 and stored as float32, one row per input."""
    n, d = z.shape
    m = w.shape[1]
    out = np.empty((n, m), dtype=np.float32)
    acc = np.empty(m)
    for i in range(n):
        for j in range(m):
            acc[j] = b[j]
        for k in range(d):
            zk = z[i, k]
            for j in range(m):  # contiguous: vectorised
                acc[j] += zk * w[k, j]
        for j in range(m):
            out[i, j] = acc[j]
    return out


@njit(cache=True, nogil=True)
def _nn_output(t, w2, b2, y_mean, y_scale):
    """Return the outputs (N, n_out) in SI units from the hidden activations t (N, n_out * h), summed in float64."""
    n = t.shape[0]
    n_out, h = w2.shape
    out = np.empty((n, n_out))
    for i in range(n):
        for o in range(n_out):
            acc = b2[o]
            for j in range(h):
                acc += t[i, o * h + j] * w2[o, j]
            out[i, o] = acc * y_scale[o] + y_mean[o]
    return out


#: The most the float32 activations move one hidden unit's output (dimensionless, tanh's range): the
#: pre-activation's rounding to float32 (2^-24 relative, times max |a| sech^2(a) = 0.45) plus numpy's float32
#: tanh (within 2 ulp, 2 x 2^-24 below 1), rounded up to 2^-22. ``Surrogate.nn_error_bound`` scales it to outputs.
NN_ACTIVATION_ERROR = 2.0**-22


def _nn_evaluate(z: np.ndarray, packed: tuple[np.ndarray, np.ndarray], a: dict[str, np.ndarray]) -> np.ndarray:
    """Return the one-hidden-layer tanh networks' outputs (N, n_out, SI units) for standardised inputs z.

    The activations are float32: numpy's float32 tanh is SIMD (AVX2) where its float64 tanh is a scalar loop on
    this kind of machine, 13 ns a value against 2.6; it was two thirds of the 3D NLQR's solve (its 4 x 5^4
    candidates times 70 hidden units: 3.8 against 1.8 ms, docs/reproduction.md). Both sums stay float64, so the
    outputs move by at most ``Surrogate.nn_error_bound`` (~1e-6 of the outputs' units, 1e-3 of the fit's error).
    """
    hidden = _nn_hidden(z, packed[0], packed[1])
    np.tanh(hidden, out=hidden)
    return _nn_output(hidden, a["w2"], a["b2"], a["y_mean"], a["y_scale"])


class NetworkLayers(NamedTuple):
    """A one-hidden-layer tanh network's arrays as prediction uses them (inputs standardised by x_mean, x_scale)."""

    w1: np.ndarray  # (n_in, n_out * h): every output's first layer side by side
    b1: np.ndarray  # (n_out * h,)
    w2: np.ndarray  # (n_out, h)
    b2: np.ndarray  # (n_out,)
    x_mean: np.ndarray  # (n_in,) states then controls
    x_scale: np.ndarray
    y_mean: np.ndarray  # (n_out,)
    y_scale: np.ndarray


@dataclass
class Surrogate:
    """A fitted surrogate of the step map, evaluated from plain arrays."""

    kind: str
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    output_names: tuple[str, ...]
    params: SlipParams
    domain: np.ndarray  # (n_inputs, 2) box of the training inputs
    arrays: dict[str, np.ndarray]
    info: dict = field(default_factory=dict)
    estimators: list = field(default_factory=list, repr=False, compare=False)  # sklearn objects, never saved
    _nn_packed: tuple | None = field(default=None, init=False, repr=False, compare=False)  # from arrays, never saved

    def __post_init__(self) -> None:
        self.arrays = {k: np.ascontiguousarray(v, dtype=float) for k, v in self.arrays.items()}
        if self.kind == "nn" and "w1" in self.arrays:  # every output's first layer side by side: (d, n_out * h)
            n_out, d, h = self.arrays["w1"].shape
            self._nn_packed = (np.ascontiguousarray(self.arrays["w1"].transpose(1, 0, 2).reshape(d, n_out * h)),
                               np.ascontiguousarray(self.arrays["b1"].reshape(-1)))

    # ------------------------------------------------------------------ prediction
    @property
    def input_names(self) -> tuple[str, ...]:
        """Return the input column names: states then controls."""
        return self.state_names + self.control_names

    def predict(self, inputs: np.ndarray) -> np.ndarray:
        """Return predicted next states (N, n_out) for inputs (N, n_in) in SI units."""
        x = np.atleast_2d(np.asarray(inputs, dtype=float))
        if x.shape[1] != len(self.input_names):
            raise ValueError(f"{self.kind} surrogate takes {len(self.input_names)} inputs {self.input_names}, "
                             f"got {x.shape[1]}")
        return self._evaluate(x)

    def predict_controls(self, state: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """Return predictions (N, n_out) for one state and a batch of candidate controls (N, n_u)."""
        u = np.ascontiguousarray(np.atleast_2d(np.asarray(controls, dtype=float)))
        if u.shape[1] != len(self.control_names):
            raise ValueError(f"{self.kind} surrogate takes {len(self.control_names)} controls, got {u.shape[1]}")
        s = np.ascontiguousarray(np.asarray(state, dtype=float).ravel())
        a = self.arrays
        return self._from_standardised(_standardise(s, u, a["x_mean"], a["x_scale"]))

    def _evaluate(self, x: np.ndarray) -> np.ndarray:
        a = self.arrays
        z = np.ascontiguousarray((x - a["x_mean"]) / a["x_scale"])
        return self._from_standardised(z)

    def _from_standardised(self, z: np.ndarray) -> np.ndarray:
        a = self.arrays
        if self.kind == "p2":
            return _p2_kernel(z, a["coef"], a["intercept"], a["y_mean"], a["y_scale"])
        if self.kind == "nn":
            return _nn_evaluate(z, self._nn_packed, a)
        y = np.empty((z.shape[0], len(self.output_names)))
        beta = a.get("beta")  # an explicit constant basis (MATLAB fitrgp's), absent in the kernel-constant form
        for o in range(len(self.output_names)):
            y[:, o] = _gp_mean(z, a["x_train"], a["alpha"][o], a["inv_length_scale"][o], float(a["amplitude"][o]),
                               float(a["constant"][o]))
            if beta is not None:
                y[:, o] += float(beta[o])
        return y * a["y_scale"] + a["y_mean"]

    def in_domain(self, state: np.ndarray, control: np.ndarray | None = None, margin: float = 0.0) -> bool:
        """Return True when the state (and control, if given) lie in the training box."""
        s = np.asarray(state, dtype=float).ravel()
        ns = len(self.state_names)
        if not np.all(np.isfinite(s)):
            return False
        lo, hi = self.domain[:, 0], self.domain[:, 1]
        span = hi - lo
        ok = np.all(s >= lo[:ns] - margin * span[:ns]) and np.all(s <= hi[:ns] + margin * span[:ns])
        if control is not None:
            u = np.asarray(control, dtype=float).ravel()
            ok = ok and np.all(np.isfinite(u)) and np.all(u >= lo[ns:] - 1e-12) and np.all(u <= hi[ns:] + 1e-12)
        return bool(ok)

    def nn_layers(self) -> NetworkLayers:
        """Return an NN surrogate's layers as its prediction uses them (first layer packed, every output's side by
        side), and its input and output scaling: what a compiled search over its controls needs."""
        if self.kind != "nn":
            raise ValueError(f"a {self.kind} surrogate has no layers")
        a = self.arrays
        w1, b1 = self._nn_packed
        return NetworkLayers(w1, b1, a["w2"], a["b2"], a["x_mean"], a["x_scale"], a["y_mean"], a["y_scale"])

    def nn_error_bound(self) -> np.ndarray:
        """Return the most the float32 activations move each output of an NN surrogate (outputs' SI units)."""
        if self.kind != "nn":
            raise ValueError(f"a {self.kind} surrogate has no activations")
        a = self.arrays
        return NN_ACTIVATION_ERROR * np.abs(a["w2"]).sum(axis=1) * np.abs(a["y_scale"])

    def n_constants(self) -> int:
        """Return the number of fitted constants per output (the paper counts these)."""
        a = self.arrays
        if self.kind == "p2":
            return int(a["coef"].shape[1])
        if self.kind == "nn":
            return int(a["w1"][0].size + a["b1"][0].size + a["w2"][0].size + 1)
        return int(a["inv_length_scale"].shape[1] + 2)  # hyper-parameters: length scales, amplitude, constant

    # ------------------------------------------------------------------ files
    def header(self) -> dict:
        """Return the JSON header stored in the model file."""
        return {"format": FORMAT, "kind": self.kind, "state_names": list(self.state_names),
                "control_names": list(self.control_names), "output_names": list(self.output_names),
                "params": self.params.to_dict(), "domain": self.domain.tolist(), "info": self.info}

    def save(self, path: str) -> str:
        """Write the model atomically (temporary file, then rename); return the file's sha256."""
        with atomic_write(path) as fh:
            np.savez(fh, header=np.array(json.dumps(self.header(), sort_keys=True)),
                     **{f"a_{k}": v for k, v in sorted(self.arrays.items())})
        return file_sha256(path)


_REQUIRED = {
    "p2": ("x_mean", "x_scale", "y_mean", "y_scale", "coef", "intercept"),
    "gp": ("x_mean", "x_scale", "y_mean", "y_scale", "x_train", "alpha", "inv_length_scale", "amplitude", "constant"),
    "nn": ("x_mean", "x_scale", "y_mean", "y_scale", "w1", "b1", "w2", "b2"),
}


def load_surrogate(path: str, expected_sha256: str | None = None, params: SlipParams | None = None) -> Surrogate:
    """Return the surrogate in path; refuses (ModelFileError) a hash, format or parameter mismatch."""
    name = os.path.basename(path)
    if not os.path.isfile(path):
        raise ModelFileError(f"model file {path} is missing")
    if expected_sha256 is not None:
        got = file_sha256(path)
        if got != expected_sha256:
            raise ModelFileError(f"model file {name}: sha256 {got[:12]}... does not match the manifest's "
                                 f"{expected_sha256[:12]}... (file altered or replaced)")
    header, raw = read_npz(path, FORMAT, "a slip model file")
    return _surrogate(name, header, raw, params)


def load_model(name: str, models_dir: str, params: SlipParams | None = None) -> Surrogate:
    """Return the named surrogate from models_dir, verified against the manifest (see manifest.checked_npz)."""
    entry, header, raw = checked_npz(models_dir, name, KINDS, FORMAT, "a slip model file")
    s = _surrogate(entry["file"], header, raw, params)
    if s.kind != entry["kind"]:
        raise ModelFileError(f"model file {entry['file']}: kind {s.kind!r}, manifest says {entry['kind']!r}")
    return s


def _surrogate(name: str, header: dict, raw: dict, params: SlipParams | None) -> Surrogate:
    arrays = {k[2:]: v for k, v in raw.items() if k.startswith("a_")}
    kind = header.get("kind")
    if kind not in KINDS:
        raise ModelFileError(f"model file {name}: unknown kind {kind!r}")
    missing = [k for k in _REQUIRED[kind] if k not in arrays]
    if missing:
        raise ModelFileError(f"model file {name}: missing arrays {missing}")
    for k, v in arrays.items():
        if v.dtype.kind not in "fi" or not np.all(np.isfinite(v)):
            raise ModelFileError(f"model file {name}: array {k} is not finite numeric data")
    try:
        file_params = SlipParams.from_dict(header["params"])
    except (KeyError, TypeError, ValueError) as e:
        raise ModelFileError(f"model file {name}: bad physical parameters ({e})") from None
    if params is not None and not file_params.matches(params):
        raise ModelFileError(f"model file {name}: trained for {file_params.to_dict()}, requested {params.to_dict()}")
    s = Surrogate(kind, tuple(header["state_names"]), tuple(header["control_names"]), tuple(header["output_names"]),
                  file_params, np.asarray(header["domain"], dtype=float), arrays, header.get("info", {}))
    n_in, n_out = len(s.input_names), len(s.output_names)
    shapes_ok = (s.domain.shape == (n_in, 2) and arrays["x_mean"].shape == (n_in,)
                 and arrays["y_mean"].shape == (n_out,) and arrays.get("beta", np.zeros(n_out)).shape == (n_out,))
    if not shapes_ok:
        raise ModelFileError(f"model file {name}: array shapes do not match its {n_in} inputs / {n_out} outputs")
    return s
