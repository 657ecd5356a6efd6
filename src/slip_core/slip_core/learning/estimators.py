"""One scikit-learn estimator per surrogate family, exported to the plain arrays of a model file.

Each estimator follows scikit-learn's conventions: hyper-parameters are explicit keywords,
``fit(z, t)`` takes standardised inputs (N, d) and outputs (N, n_out) and returns self, and
``export()`` gives the arrays that :class:`slip_core.artifacts.surrogate.Surrogate` evaluates.
``settings()`` is every keyword that changes a fit; it is recorded in the manifest.  Fits run with
the BLAS pinned to one thread (threadpoolctl), so a fit does not depend on how many cores the
machine has; the kernels OpenBLAS picks for the CPU can still move the last bits (see
docs/reproduction.md for what is asserted on every machine).
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass, field

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, WhiteKernel
from sklearn.gaussian_process.kernels import ConstantKernel as C
from sklearn.linear_model import LinearRegression
from sklearn.neural_network import MLPRegressor
from sklearn.preprocessing import PolynomialFeatures
from threadpoolctl import threadpool_limits

from ..artifacts.surrogate import KINDS, Surrogate
from ..physics.params import SlipParams


def _fit_quietly(est, z: np.ndarray, t: np.ndarray, label: str, notes: list[str]):
    """Fit est on one BLAS thread; append any convergence warning to notes; return est."""
    with warnings.catch_warnings(record=True) as caught, threadpool_limits(limits=1):
        warnings.simplefilter("always", ConvergenceWarning)
        est.fit(z, t)
    notes += [f"{label}: {w.message}".splitlines()[0] for w in caught]
    return est


@dataclass
class P2Estimator:
    """Quadratic polynomial (all degree <= 2 monomials) by least squares, one coefficient row per output."""

    estimators_: list = field(default_factory=list, repr=False)
    notes_: list = field(default_factory=list, repr=False)

    def settings(self) -> dict:
        """Return the fit settings (none: least squares has no hyper-parameters)."""
        return {"degree": 2}

    def fit(self, z: np.ndarray, t: np.ndarray, output_names: tuple[str, ...] = ()) -> P2Estimator:
        """Fit all outputs at once on standardised data; return self."""
        self.features_ = PolynomialFeatures(degree=2, include_bias=True)
        phi = self.features_.fit_transform(z)
        self.estimators_ = [_fit_quietly(LinearRegression(fit_intercept=False), phi, t, "p2", self.notes_)]
        self.n_out_ = t.shape[1]
        return self

    def export(self) -> dict[str, np.ndarray]:
        """Return the coefficient arrays (coef (n_out, n_features), intercept zeros)."""
        return {"coef": np.atleast_2d(self.estimators_[0].coef_), "intercept": np.zeros(self.n_out_)}

    def describe(self) -> str:
        """Return the estimator's one-line description for the manifest."""
        return "PolynomialFeatures(degree=2) + LinearRegression (least squares)"


#: The GLS constant basis: alternations of the hyper-parameter fit and beta, and when beta has settled.
GLS_ITERATIONS, GLS_TOL = 5, 1e-6


@dataclass
class GPEstimator:
    """Gaussian process per output: C * RBF (isotropic, as MATLAB's fitrgp, or ARD) + White noise, and a constant.

    ``basis="kernel"``: the constant is a kernel term C (a Gaussian prior on it, scikit-learn's usual form).
    ``basis="gls"``: the constant is an explicit basis beta estimated by generalised least squares,
    beta = (1' K^-1 y) / (1' K^-1 1), alternated with the hyper-parameter fit until beta settles
    (MATLAB fitrgp's BasisFunction 'constant', the paper's tool); the mean is beta + k(x)' K^-1 (y - beta).
    """

    ard: bool = False
    basis: str = "kernel"
    n_restarts: int | None = None  # None: 2 up to 300 training points, else 0 (O(n^3) per restart)
    random_state: int = 0
    estimators_: list = field(default_factory=list, repr=False)
    notes_: list = field(default_factory=list, repr=False)

    def settings(self) -> dict:
        """Return every setting that changes the fit (restarts resolved once fitted)."""
        out = {"ard": self.ard, "n_restarts": getattr(self, "n_restarts_", self.n_restarts),
               "random_state": self.random_state}
        if self.basis != "kernel":
            out["basis"] = self.basis
        return out

    def fit(self, z: np.ndarray, t: np.ndarray, output_names: tuple[str, ...] = ()) -> GPEstimator:
        """Fit one GP per output on standardised data; return self."""
        d = z.shape[1]
        if self.basis not in ("kernel", "gls"):
            raise ValueError(f"GP basis must be 'kernel' or 'gls', got {self.basis!r}")
        self.n_restarts_ = (2 if z.shape[0] <= 300 else 0) if self.n_restarts is None else int(self.n_restarts)
        self.estimators_, self.beta_ = [], []
        for o in range(t.shape[1]):
            length = np.ones(d) if self.ard else 1.0
            label = output_names[o] if o < len(output_names) else str(o)
            if self.basis == "kernel":
                kernel = (C(1.0, (1e-3, 1e3)) * RBF(length, (1e-2, 1e3)) + C(0.1, (1e-8, 1e3))
                          + WhiteKernel(1e-6, (1e-12, 1e-1)))
                gp = GaussianProcessRegressor(kernel, normalize_y=False, n_restarts_optimizer=self.n_restarts_,
                                              random_state=self.random_state)
                self.estimators_.append(_fit_quietly(gp, z, t[:, o], label, self.notes_))
                self.beta_.append(0.0)
                continue
            beta = float(np.mean(t[:, o]))
            for _ in range(GLS_ITERATIONS):
                kernel = C(1.0, (1e-3, 1e3)) * RBF(length, (1e-2, 1e3)) + WhiteKernel(1e-6, (1e-12, 1e-1))
                gp = _fit_quietly(GaussianProcessRegressor(kernel, normalize_y=False,
                                                           n_restarts_optimizer=self.n_restarts_,
                                                           random_state=self.random_state),
                                  z, t[:, o] - beta, label, self.notes_)
                k_inv = np.linalg.solve(gp.kernel_(z), np.column_stack([np.ones(len(z)), t[:, o]]))
                new = float(k_inv[:, 1].sum() / k_inv[:, 0].sum())  # (1' K^-1 y) / (1' K^-1 1)
                if abs(new - beta) < GLS_TOL:
                    break
                beta = new
            # at the final hyper-parameters: beta exactly by GLS, and the weights that go with it
            k = gp.kernel_(z)
            k_inv = np.linalg.solve(k, np.column_stack([np.ones(len(z)), t[:, o]]))
            beta = float(k_inv[:, 1].sum() / k_inv[:, 0].sum())
            gp.alpha_ = np.linalg.solve(k, t[:, o] - beta)
            self.estimators_.append(gp)
            self.beta_.append(beta)
        self.x_train_ = z.copy()
        self.d_ = d
        return self

    def export(self) -> dict[str, np.ndarray]:
        """Return the posterior-mean arrays: training inputs, alpha, inverse length scales, amplitude, constant."""
        alphas, inv_ls, amps, consts = [], [], [], []
        for gp in self.estimators_:
            k = gp.kernel_
            scaled = k.k1.k1 if self.basis == "kernel" else k.k1  # C * RBF
            amps.append(float(scaled.k1.constant_value))
            inv_ls.append(1.0 / np.atleast_1d(scaled.k2.length_scale).astype(float) * np.ones(self.d_))
            consts.append(float(k.k1.k2.constant_value) if self.basis == "kernel" else 0.0)
            alphas.append(gp.alpha_.ravel())
        out = {"x_train": self.x_train_, "alpha": np.array(alphas), "inv_length_scale": np.array(inv_ls),
               "amplitude": np.array(amps), "constant": np.array(consts)}
        if self.basis == "gls":
            out["beta"] = np.array(self.beta_)
        return out

    def describe(self) -> str:
        """Return the estimator's one-line description for the manifest."""
        if self.basis == "gls":
            return (f"GaussianProcessRegressor(C*RBF({'ARD' if self.ard else 'isotropic'}) + White) + constant "
                    "basis by GLS (fitrgp's BasisFunction 'constant')")
        return f"GaussianProcessRegressor(C*RBF({'ARD' if self.ard else 'isotropic'}) + C + White)"

    def kernels(self) -> list[str]:
        """Return the fitted kernels as text, one per output."""
        return [str(gp.kernel_) for gp in self.estimators_]


@dataclass
class NNEstimator:
    """One-hidden-layer tanh network per output, trained by L-BFGS."""

    hidden: int = 14
    alpha: float = 1e-4
    max_iter: int = 5000
    tol: float = 1e-10
    random_state: int = 0
    estimators_: list = field(default_factory=list, repr=False)
    notes_: list = field(default_factory=list, repr=False)

    def settings(self) -> dict:
        """Return every setting that changes the fit."""
        return {k: v for k, v in asdict(self).items() if not k.endswith("_")}

    def fit(self, z: np.ndarray, t: np.ndarray, output_names: tuple[str, ...] = ()) -> NNEstimator:
        """Fit one network per output on standardised data; return self."""
        self.estimators_ = []
        for o in range(t.shape[1]):
            mlp = MLPRegressor(hidden_layer_sizes=(self.hidden,), activation="tanh", solver="lbfgs",
                               max_iter=self.max_iter, alpha=self.alpha, random_state=self.random_state, tol=self.tol)
            label = output_names[o] if o < len(output_names) else str(o)
            self.estimators_.append(_fit_quietly(mlp, z, t[:, o], label, self.notes_))
        return self

    def export(self) -> dict[str, np.ndarray]:
        """Return the weights: w1 (n_out, d, h), b1 (n_out, h), w2 (n_out, h), b2 (n_out,)."""
        e = self.estimators_
        return {"w1": np.array([m.coefs_[0] for m in e]), "b1": np.array([m.intercepts_[0] for m in e]),
                "w2": np.array([m.coefs_[1][:, 0] for m in e]), "b2": np.array([float(m.intercepts_[1][0]) for m in e])}

    def describe(self) -> str:
        """Return the estimator's one-line description for the manifest."""
        return f"MLPRegressor(hidden=({self.hidden},), tanh, lbfgs)"


ESTIMATORS = {"p2": P2Estimator, "gp": GPEstimator, "nn": NNEstimator}


def make_estimator(kind: str, seed: int = 0, **settings):
    """Return an unfitted estimator of a surrogate kind with its settings (random_state = seed)."""
    if kind not in KINDS:
        raise ValueError(f"unknown surrogate kind {kind!r}; known: {KINDS}")
    if kind != "p2":
        settings.setdefault("random_state", seed)
    return ESTIMATORS[kind](**settings)


def fit_surrogate(kind: str, x: np.ndarray, y: np.ndarray, state_names: tuple[str, ...],
                  control_names: tuple[str, ...], output_names: tuple[str, ...], params: SlipParams,
                  seed: int = 0, **settings) -> Surrogate:
    """Return a surrogate of the given kind fitted on inputs x (states then controls) and outputs y."""
    est = make_estimator(kind, seed, **settings)
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0]:
        raise ValueError(f"inputs {x.shape} and outputs {y.shape} do not pair up")
    if x.shape[0] < 2 * x.shape[1] + 2:
        raise ValueError(f"too few successful steps to fit ({x.shape[0]} rows for {x.shape[1]} inputs)")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("training data contain NaN or inf")
    x_mean, x_scale = x.mean(0), x.std(0)
    x_scale[x_scale == 0] = 1.0
    y_mean, y_scale = y.mean(0), y.std(0)
    y_scale[y_scale == 0] = 1.0
    est.fit((x - x_mean) / x_scale, (y - y_mean) / y_scale, tuple(output_names))
    arrays = {"x_mean": x_mean, "x_scale": x_scale, "y_mean": y_mean, "y_scale": y_scale, **est.export()}
    info: dict = {"n_train": int(x.shape[0]), "seed": int(seed), "estimator": est.describe(),
                  "settings": est.settings()}
    if kind == "gp":
        info["kernels"] = est.kernels()
    if est.notes_:
        info["fit_warnings"] = list(est.notes_)
    domain = np.column_stack([x.min(0), x.max(0)])
    s = Surrogate(kind, tuple(state_names), tuple(control_names), tuple(output_names), params, domain, arrays, info,
                  list(est.estimators_))
    info["constants_per_output"] = s.n_constants()
    return s
