"""Surrogates fitted with scikit-learn, safe model files, manifest checks, reproducibility."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from slip_core.artifacts.manifest import ModelFileError, read_manifest
from slip_core.artifacts.registry import verify_models
from slip_core.artifacts.surrogate import load_model, load_surrogate
from slip_core.learning.datasets import Dataset, paper_dataset
from slip_core.learning.estimators import fit_surrogate
from slip_core.learning.training import DEFAULT_SPECS, ModelSpec, metrics, split, train


@pytest.fixture(scope="module")
def grid(paper):
    ds = paper_dataset(paper, progress=False)
    ok = ds.success
    return np.hstack([ds.states[ok], ds.controls[ok]]), ds.next_states[ok]


@pytest.mark.parametrize("kind", ["p2", "gp", "nn"])
def test_array_predictor_equals_sklearn(paper, grid, kind):
    x, y = grid
    tr, te = split(len(x), 0)
    s = fit_surrogate(kind, x[tr], y[tr], ("vx", "z"), ("touchdown_angle",), ("vx", "z"), paper)
    z = (x[te] - s.arrays["x_mean"]) / s.arrays["x_scale"]
    if kind == "p2":
        from sklearn.preprocessing import PolynomialFeatures

        ref = s.estimators[0].predict(PolynomialFeatures(2).fit_transform(z))
    else:
        ref = np.column_stack([e.predict(z) for e in s.estimators])
    ref = ref * s.arrays["y_scale"] + s.arrays["y_mean"]
    # GP: sklearn scales inputs before differencing, we difference then scale; with a near-singular
    # kernel matrix the weights alpha are large and amplify that rounding to ~1e-8
    tol = 1e-7 if kind == "gp" else 1e-10
    # NN: the activations are float32 (numpy's SIMD tanh); the bound follows from their rounding and the weights
    atol = s.nn_error_bound() + tol if kind == "nn" else np.full(ref.shape[1], tol)
    got = s.predict(x[te])
    for o in range(ref.shape[1]):
        np.testing.assert_allclose(got[:, o], ref[:, o], rtol=tol, atol=float(atol[o]))
    # the batch path used by the controllers gives the same numbers
    np.testing.assert_allclose(s.predict_controls(x[te[0], :2], x[te, 2:3]),
                               s.predict(np.column_stack([np.tile(x[te[0], :2], (len(te), 1)), x[te, 2:3]])),
                               rtol=1e-12)


def test_constants_per_output_match_paper(models_dir, paper):
    """Counted from the loaded arrays: P2 10 and the 14-unit network 71 constants per output (paper, sec. 5)."""
    assert load_model("p2", models_dir, paper).n_constants() == 10
    assert load_model("nn", models_dir, paper).n_constants() == 71


def test_committed_models_verify_and_are_small(models_dir):
    rows = verify_models(models_dir)
    assert rows and all(r["ok"] for r in rows), rows
    total = sum(os.path.getsize(os.path.join(models_dir, f)) for f in os.listdir(models_dir))
    assert total < 5 * 2**20


def _test_accuracy(models_dir, name, paper, grid):
    """Within-90 % accuracy (percent) of a model on the paper grid's test split, computed now."""
    x, y = grid
    _, te = split(len(x), seed=0)
    return metrics(y[te], load_model(name, models_dir, paper).predict(x[te]), ("vx", "z"))


def test_committed_accuracy_near_paper(models_dir, paper, grid):
    for name, paper_vx in (("p2", 87.0), ("gp", 91.0), ("nn", 91.0)):
        acc = _test_accuracy(models_dir, name, paper, grid)
        assert abs(acc["vx"]["within_90pct_accuracy"] - paper_vx) <= 10.0
        assert acc["z"]["within_90pct_accuracy"] >= 95.0


@pytest.fixture(scope="module")
def retrained(tmp_path_factory, paper):
    d = tmp_path_factory.mktemp("retrained")
    train(tuple(s for s in DEFAULT_SPECS if s.design == "paper-grid"), str(d), paper, seed=0, progress=False)
    return str(d)


def test_retraining_reproduces_p2_to_1e_12(retrained, models_dir, paper):
    """Least squares has one answer: the same to 1e-12 on every machine (OpenBLAS kernels included)."""
    rng = np.random.default_rng(1)
    x = np.column_stack([rng.uniform(0.5, 5, 200), rng.uniform(0.95, 1.15, 200), rng.uniform(0.1, 1.0, 200)])
    a = load_model("p2", models_dir, paper).predict(x)
    b = load_model("p2", retrained, paper).predict(x)
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ["gp", "nn"])
def test_retrained_gp_and_nn_are_as_accurate_as_the_committed(retrained, models_dir, paper, grid, name):
    """Iterative fits may land on another optimum on another CPU: what must hold is their accuracy."""
    a = _test_accuracy(models_dir, name, paper, grid)
    b = _test_accuracy(retrained, name, paper, grid)
    for out in ("vx", "z"):
        assert abs(a[out]["within_90pct_accuracy"] - b[out]["within_90pct_accuracy"]) <= 3.0
        assert b[out]["rmse"] <= 1.5 * a[out]["rmse"] + 1e-6


def test_retrained_models_give_the_same_eval_shares(retrained, models_dir, paper):
    """The controllers on the retrained GP and NN stabilise the same share of the 90 conditions (to 2)."""
    from slip_core.control.regulator import paper_regulator
    from slip_core.reports.evaluation import evaluate, summarise

    x_star = paper_regulator(paper).x0
    names = ["nlqr-gp", "nlqr-nn"]
    ours = summarise(evaluate(names, models_dir, paper, progress=False), x_star)
    new = summarise(evaluate(names, retrained, paper, progress=False), x_star)
    for n in names:
        assert abs(ours[n]["stabilized_pct"] - new[n]["stabilized_pct"]) <= 100 * 2 / 90 + 1e-9, (n, ours, new)


def test_fit_settings_are_recorded_in_the_manifest(retrained):
    m = read_manifest(retrained)["models"]
    assert m["gp"]["fit_settings"] == {"ard": False, "n_restarts": 2, "random_state": 0}
    assert m["nn"]["fit_settings"]["hidden"] == 14 and m["nn"]["fit_settings"]["random_state"] == 0
    assert m["p2"]["fit_settings"] == {"degree": 2}
    assert read_manifest(retrained)["library_versions"]["threadpoolctl"]


def _copy_models(models_dir, tmp_path):
    d = tmp_path / "models"
    shutil.copytree(models_dir, d)
    return d


def test_tampered_file_refused_with_name_and_reason(models_dir, tmp_path, paper):
    d = _copy_models(models_dir, tmp_path)
    raw = bytearray((d / "p2.npz").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (d / "p2.npz").write_bytes(bytes(raw))
    with pytest.raises(ModelFileError, match=r"p2\.npz.*sha256"):
        load_model("p2", str(d), paper)
    r = subprocess.run([sys.executable, "-m", "slip_core", "models", "--dir", str(d)], capture_output=True,
                       text=True)
    assert r.returncode == 2 and "p2" in r.stderr and "REFUSED" in r.stdout


def test_missing_file_and_wrong_params_refused(models_dir, tmp_path, paper):
    d = _copy_models(models_dir, tmp_path)
    os.remove(d / "nn.npz")
    with pytest.raises(ModelFileError, match="missing"):
        load_model("nn", str(d), paper)
    with pytest.raises(ModelFileError, match="trained for"):
        load_model("p2", str(d), paper.with_(mass=80.0))


def test_model_file_never_unpickles(tmp_path, paper):
    """A file carrying a pickled object is refused as a format error, and nothing is executed."""
    marker = tmp_path / "executed"
    path = tmp_path / "evil.npz"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    np.savez(path, header=np.array(json.dumps({"format": "slip-surrogate/1", "kind": "p2"})),
             a_coef=np.array([Evil()], dtype=object))
    with pytest.raises(ModelFileError):
        load_surrogate(str(path))
    assert not marker.exists()


def test_in_domain(models_dir, paper):
    m = load_model("p2", models_dir, paper)
    assert m.in_domain([2.0, 1.05])
    assert not m.in_domain([9.0, 1.05])
    assert not m.in_domain([np.nan, 1.05])


def test_empty_or_all_failure_dataset_refused_without_leftovers(tmp_path, paper):
    ds = paper_dataset(paper, progress=False)
    bad = Dataset(ds.states, ds.controls, ds.next_states, np.full_like(ds.codes, 4), ds.state_names,
                  ds.control_names, paper, "paper-grid")
    bad.save(str(tmp_path / "bad.npz"))
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="no successful steps"):
        train((ModelSpec("p2", "p2", "paper-grid"),), str(out), paper, dataset_path=str(tmp_path / "bad.npz"),
              progress=False)
    assert not out.exists() or not any(out.iterdir())


def test_dataset_of_other_parameters_refused(tmp_path, paper):
    ds = paper_dataset(paper.with_(stiffness=12_000.0), progress=False)
    ds.save(str(tmp_path / "other.npz"))
    with pytest.raises(ValueError, match="simulated with"):
        train((ModelSpec("p2", "p2", "paper-grid"),), str(tmp_path / "o"), paper,
              dataset_path=str(tmp_path / "other.npz"), progress=False)


def test_nan_in_training_data_refused(paper, grid):
    x, y = grid
    y = y.copy()
    y[3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fit_surrogate("p2", x, y, ("vx", "z"), ("touchdown_angle",), ("vx", "z"), paper)


def test_altered_dataset_file_refused(tmp_path, paper):
    ds = paper_dataset(paper, progress=False)
    p = tmp_path / "d.npz"
    ds.save(str(p))
    z = dict(np.load(p, allow_pickle=False))
    z["states"] = z["states"] + 1e-3
    np.savez(p, **z)
    with pytest.raises(ValueError, match="hash"):
        Dataset.load(str(p))


def test_unknown_model_kind_is_refused_by_name(models_dir, tmp_path):
    d = _copy_models(models_dir, tmp_path)
    m = json.loads((d / "manifest.json").read_text())
    m["models"]["deadbeat-2d"]["kind"] = "bogus"
    (d / "manifest.json").write_text(json.dumps(m))
    rows = {r["name"]: r for r in verify_models(str(d))}
    assert not rows["deadbeat-2d"]["ok"] and "unknown kind 'bogus'" in rows["deadbeat-2d"]["problem"]
    assert rows["p2"]["ok"]


def test_manifest_file_outside_the_models_directory_is_refused(models_dir, tmp_path, paper):
    d = _copy_models(models_dir, tmp_path)
    shutil.copy(d / "p2.npz", tmp_path / "outside.npz")
    m = json.loads((d / "manifest.json").read_text())
    m["models"]["p2"]["file"] = "../outside.npz"
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ModelFileError, match="inside its directory|outside the models directory"):
        load_model("p2", str(d), paper)


def test_gp_with_an_explicit_constant_basis_by_gls(tmp_path, paper):
    """fitrgp's form. Far from the data the mean reverts to the GLS constant beta, which is the
    K^-1-weighted mean of the targets; the file round-trips through the checked loader."""
    from slip_core.artifacts.surrogate import load_surrogate
    from slip_core.learning.estimators import fit_surrogate

    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(1, 3, 40), rng.uniform(0.95, 1.1, 40), rng.uniform(0.2, 0.5, 40)])
    y = np.column_stack([2.0 + 0.3 * np.sin(3 * x[:, 0]) + x[:, 2], 1.0 + 0.05 * np.cos(4 * x[:, 1])])
    s = fit_surrogate("gp", x, y, ("vx", "z"), ("touchdown_angle",), ("vx", "z"), paper, basis="gls")
    assert s.info["settings"]["basis"] == "gls" and "GLS" in s.info["estimator"]
    beta = s.arrays["beta"]
    assert beta.shape == (2,) and np.all(s.arrays["constant"] == 0.0)
    far = s.predict(np.array([[100.0, 50.0, 40.0]]))[0]  # no kernel weight left: the mean is beta
    np.testing.assert_allclose(far, beta * s.arrays["y_scale"] + s.arrays["y_mean"], rtol=1e-9)
    for o in range(2):  # beta = (1' K^-1 t) / (1' K^-1 1) at the fitted hyper-parameters
        gp = s.estimators[o]
        z = (x - s.arrays["x_mean"]) / s.arrays["x_scale"]
        t = (y[:, o] - s.arrays["y_mean"][o]) / s.arrays["y_scale"][o]
        k_inv = np.linalg.solve(gp.kernel_(z), np.column_stack([np.ones(len(z)), t]))
        assert beta[o] == pytest.approx(k_inv[:, 1].sum() / k_inv[:, 0].sum(), abs=1e-5)
    np.testing.assert_allclose(s.predict(x), y, atol=0.02)
    path = str(tmp_path / "gp.npz")
    s.save(path)
    back = load_surrogate(path, params=paper)
    np.testing.assert_array_equal(back.predict(x[:5]), s.predict(x[:5]))
