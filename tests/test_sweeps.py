"""The sweep engine on real Dask: a LocalCluster, a real scheduler with two worker processes, a worker
SIGKILLed mid-sweep, a client SIGKILLed and resumed; models as checked bytes; the domain's mesh exploration."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from slip_core.sweeps.basin import BASIN_ARRAYS
from slip_core.sweeps.store import SweepStore

#: A sweep slow enough to interrupt: nlqr-exact (~5 ms a solve), 10 steps, 2 states per task.
SLOW = ["--controllers", "dlqr,nlqr-exact", "--vx", "1:4:8", "--z", "0.97:1.13:6", "--steps", "10", "--chunk", "2"]


def slip(*args, env=None, **kw):
    """Run the slip CLI; return the CompletedProcess (text)."""
    return subprocess.run([sys.executable, "-m", "slip_core", *args], capture_output=True, text=True, env=env,
                          timeout=600, **kw)


def results(path):
    """Return {controller: {array: values}} of a basin store."""
    s = SweepStore.read(path)
    return {c: {a.name: s.array(c, a.name) for a in BASIN_ARRAYS} for c in s.parts()}


def assert_same(a, b):
    assert a.keys() == b.keys()
    for c in a:
        for name in a[c]:
            np.testing.assert_array_equal(a[c][name], b[c][name], err_msg=f"{c}/{name}")


def done_tasks(path):
    """Return how many tasks of a store are done (0 while it does not exist yet)."""
    try:
        s = SweepStore.read(path)
        return sum(s.n_chunks - len(s.missing(p)) for p in s.parts())
    except Exception:  # noqa: BLE001 - not created yet, or being created
        return 0


@pytest.fixture(scope="module")
def reference_sweep(tmp_path_factory):
    """The SLOW sweep run once without interruption, on a LocalCluster of 2 worker processes."""
    out = str(tmp_path_factory.mktemp("ref") / "basin.zarr")
    r = slip("sweep", "basin", *SLOW, "--out", out, "--workers", "2", "--json")
    assert r.returncode == 0, r.stderr
    return out, json.loads(r.stdout)


class Cluster:
    """A real `dask scheduler` and `dask worker` processes on 127.0.0.1, started and stopped by the test."""

    def __init__(self, tmp, n_workers=2, worker_env=None):
        self.procs = []
        self.sched_file = str(tmp / "scheduler.json")
        dask = shutil.which("dask")
        assert dask, "the dask command line comes with distributed"
        self.procs.append(subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0",
                                            "--no-dashboard", "--scheduler-file", self.sched_file],
                                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        t0 = time.monotonic()
        while not os.path.exists(self.sched_file) and time.monotonic() - t0 < 60:
            time.sleep(0.1)
        time.sleep(0.2)
        with open(self.sched_file) as fh:
            self.address = json.load(fh)["address"]
        self.workers = [subprocess.Popen([dask, "worker", self.address, "--nthreads", "1", "--no-nanny",
                                          "--no-dashboard", "--host", "127.0.0.1"], env=worker_env,
                                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                        for _ in range(n_workers)]
        self.procs += self.workers
        self.wait_workers(n_workers)

    def wait_workers(self, n, timeout=90):
        from dask.distributed import Client

        with Client(self.address, timeout="30s") as c:
            c.wait_for_workers(n, timeout=timeout)

    def close(self):
        for p in reversed(self.procs):
            if p.poll() is None:
                p.kill()
            p.wait(timeout=30)


@pytest.fixture
def cluster(tmp_path):
    c = Cluster(tmp_path)
    yield c
    c.close()


def test_parallel_map_keeps_order_and_runs_initializer_once_per_worker():
    from slip_core.sweeps.engine import Engine, parallel_map

    with Engine(workers=2) as e:
        got = parallel_map(_square_pid, list(range(40)), desc="t", progress=False, engine=e, chunksize=3,
                           initializer=_init_marker, initargs=(7,))
        assert e.n_workers() == 2
    assert [g[0] for g in got] == [i * i for i in range(40)]
    assert {g[2] for g in got} == {7}  # the initializer ran in every worker before its items
    assert len({g[1] for g in got}) <= 2 and all(g[1] != os.getpid() for g in got)  # in worker processes


_MARK = {}


def _init_marker(v):
    _MARK["v"] = v


def _square_pid(i):
    return i * i, os.getpid(), _MARK.get("v")


def test_basin_on_the_paper_points_equals_slip_eval(tmp_path, models_dir):
    """A basin sweep over the paper's 10 x 9 grid, 5 steps, gives slip eval's verdict for every initial condition."""
    from slip_core.control.regulator import paper_regulator
    from slip_core.physics.params import PAPER_2D
    from slip_core.reports.evaluation import evaluate, initial_conditions
    from slip_core.sweeps.basin import Axis, BasinSpec, run_basin
    from slip_core.sweeps.engine import Engine

    names = ("dlqr", "nlqr-p2", "deadbeat")
    spec = BasinSpec(names, Axis(0.5, 5.0, 10), Axis(0.95, 1.15, 9), steps=5, chunk=16)
    with Engine(workers=2) as e:
        doc = run_basin(spec, models_dir, str(tmp_path / "b.zarr"), engine=e, progress=False)
        ev = evaluate(list(names), models_dir, progress=False, engine=e)
    np.testing.assert_allclose(spec.states(0, spec.n_states), np.array(initial_conditions()), rtol=0, atol=1e-12)
    x_star = paper_regulator(PAPER_2D).x0
    res = results(str(tmp_path / "b.zarr"))
    for n in names:
        assert res[n]["converged"].tolist() == [r.converged(x_star) for r in ev[n]], n
        assert (res[n]["survived"] == 5).tolist() == [r.stabilized for r in ev[n]], n
        assert doc["controllers"][n]["stabilized_pct"] == pytest.approx(100 * np.mean([r.stabilized for r in ev[n]]))
    assert doc["complete"] and doc["run"]["tasks_run"] == 3 * 6


def test_sweep_on_a_real_scheduler_and_two_workers_equals_the_local_cluster(reference_sweep, cluster, tmp_path):
    ref, _ = reference_sweep
    out = str(tmp_path / "remote.zarr")
    r = slip("sweep", "basin", *SLOW, "--out", out, "--scheduler", cluster.address, "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["run"]["workers"] is None  # not a local cluster
    assert_same(results(out), results(ref))


def test_a_worker_killed_mid_sweep_loses_nothing(reference_sweep, cluster, tmp_path):
    ref, _ = reference_sweep
    out = str(tmp_path / "killed-worker.zarr")
    p = subprocess.Popen([sys.executable, "-m", "slip_core", "sweep", "basin", *SLOW, "--out", out,
                          "--scheduler", cluster.address, "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    t0 = time.monotonic()
    while done_tasks(out) < 3 and p.poll() is None and time.monotonic() - t0 < 300:
        time.sleep(0.05)
    assert p.poll() is None, "the sweep ended before a worker could be killed"
    cluster.workers[0].send_signal(signal.SIGKILL)
    stdout, stderr = p.communicate(timeout=600)
    assert p.returncode == 0, stderr
    assert cluster.workers[0].wait(timeout=10) == -signal.SIGKILL
    doc = json.loads(stdout)
    assert doc["complete"]
    assert_same(results(out), results(ref))


def test_a_killed_client_resumes_with_only_the_missing_tasks(reference_sweep, tmp_path):
    ref, ref_doc = reference_sweep
    out = str(tmp_path / "killed-client.zarr")
    p = subprocess.Popen([sys.executable, "-m", "slip_core", "sweep", "basin", *SLOW, "--out", out,
                          "--workers", "2", "--json"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    t0 = time.monotonic()
    while done_tasks(out) < 4 and p.poll() is None and time.monotonic() - t0 < 300:
        time.sleep(0.05)
    assert p.poll() is None, "the sweep ended before it could be killed"
    os.killpg(p.pid, signal.SIGKILL)  # the client and its local cluster, as a lost machine
    p.wait(timeout=30)
    store = SweepStore.read(out)
    missing = sum(len(store.missing(c)) for c in store.parts())
    total = ref_doc["run"]["tasks_run"]
    assert 0 < missing < total
    r = slip("sweep", "basin", *SLOW, "--out", out, "--workers", "2", "--resume", "--json")
    assert r.returncode == 0, r.stderr
    run = json.loads(r.stdout)["run"]
    assert run["tasks_run"] == missing and run["tasks_skipped"] == total - missing
    assert_same(results(out), results(ref))
    # a resume of another sweep into the same store is refused with one line
    other = [a if a != "10" else "9" for a in SLOW]
    r = slip("sweep", "basin", *other, "--out", out, "--resume")
    assert r.returncode == 2 and "belongs to another sweep (differs in steps)" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_workers_running_other_code_are_refused(tmp_path, root):
    """A worker whose slip_core differs (here: one comment added) is named, in one line, before any task runs."""
    pkg = tmp_path / "other" / "slip_core"
    shutil.copytree(os.path.join(root, "src", "slip_core", "slip_core"), pkg,
                    ignore=shutil.ignore_patterns("__pycache__"))
    with open(pkg / "sweeps" / "engine.py", "a") as fh:
        fh.write("# another version\n")
    env = dict(os.environ, PYTHONPATH=f"{tmp_path / 'other'}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    c = Cluster(tmp_path, n_workers=1, worker_env=env)
    try:
        r = slip("sweep", "basin", "--controllers", "dlqr", "--vx", "1:2:2", "--z", "1:1.1:2", "--steps", "2",
                 "--out", str(tmp_path / "x.zarr"), "--scheduler", c.address)
    finally:
        c.close()
    assert r.returncode == 2
    assert "runs slip_core" in r.stderr and "install the same code on every worker" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not os.path.exists(tmp_path / "x.zarr")


def test_unreachable_scheduler_is_one_line(tmp_path):
    r = slip("sweep", "basin", "--controllers", "dlqr", "--vx", "1:2:2", "--z", "1:1.1:2",
             "--out", str(tmp_path / "x.zarr"), "--scheduler", "tcp://127.0.0.1:9")
    assert r.returncode == 2 and "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_model_bundle_is_checked_against_the_manifest(models_dir, tmp_path):
    from slip_core.artifacts.bundle import ModelBundle
    from slip_core.artifacts.manifest import ModelFileError
    from slip_core.control.factory import make_controller
    from slip_core.physics.params import PAPER_2D

    b = ModelBundle.from_dir(models_dir)
    d = b.unpack(str(tmp_path))
    assert make_controller("nlqr-nn", d, PAPER_2D).solve(np.array([2.5, 1.075])).fallback is False
    files = dict(b.files)
    name = sorted(files)[0]
    blob = bytearray(files[name])
    blob[len(blob) // 2] ^= 0xFF
    files[name] = bytes(blob)
    with pytest.raises(ModelFileError, match=f"{name}: sha256 .*altered in transit"):
        ModelBundle(b.manifest, files).unpack(str(tmp_path / "t"))
    del files[name]
    with pytest.raises(ModelFileError, match="is missing"):
        ModelBundle(b.manifest, files).check()


def test_domain_frontier_follows_solved_neighbours_once():
    from slip_core.sweeps.domain import DomainSpec, frontier

    spec = DomainSpec("E1", "trajectory", ("x", "y"), ((-1, 1), (-1, 1)), (3, 4))
    solved = np.zeros(12, bool)
    solved[5] = True  # (1, 1)
    tried = np.zeros((12, 4), bool)
    wave = np.full(12, -1)
    wave[5] = 0
    f = frontier(spec, solved, tried, wave)
    # neighbours of (1, 1) along x: (0, 1) = 1 and (2, 1) = 9; along y: (1, 0) = 4 and (1, 2) = 6
    assert f == {1: [(5, 1)], 4: [(5, 3)], 6: [(5, 2)], 9: [(5, 0)]}
    tried[1, 1] = True
    assert 1 not in frontier(spec, solved, tried, wave)


def test_continuation_from_a_solved_neighbour_finds_the_same_law():
    from slip_core.control.deadbeat3d import Deadbeat3D

    db = Deadbeat3D()
    near = db.x_star + np.array([0.0, 0.0, 0.01, 0.0, 0.0])
    far = db.x_star + np.array([0.0, 0.0, 0.02, 0.0, 0.0])
    a = db.solve(near, "E1", "trajectory")
    b_ref = db.solve(far, "E1", "trajectory")
    b_nb = db.solve(far, "E1", "trajectory", start=(near, a.controls))
    assert a.ok and b_ref.ok and b_nb.ok
    assert b_nb.apex_error[-1] <= 1e-6
    np.testing.assert_allclose(b_nb.controls, b_ref.controls, atol=1e-7)


def test_domain_sweep_resumes_and_matches_deadbeat_domain(tmp_path):
    """slip sweep domain's wave 0 is slip deadbeat-domain's map; a resumed complete store runs nothing."""
    out = str(tmp_path / "d.zarr")
    r = slip("sweep", "domain", "--synergy", "E1", "--axes", "x,y", "--grid", "7x7", "--out", out,
             "--plot", str(tmp_path / "png"), "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["in_domain"] == doc["from_reference"] + doc["from_neighbours"] > 0
    assert os.path.getsize(doc["plots"][0]) > 5000
    r2 = slip("deadbeat-domain", "--synergy", "E1", "--n", "7", "--out", str(tmp_path / "dd"), "--json")
    assert r2.returncode == 0, r2.stderr
    dd = np.load(json.loads(r2.stdout)["data"])["distance"]
    s = SweepStore.read(out)
    wave = s.array("branch-0", "wave").reshape(7, 7)
    np.testing.assert_array_equal(np.isfinite(dd), wave == 0)
    np.testing.assert_allclose(dd[wave == 0], s.array("branch-0", "distance").reshape(7, 7)[wave == 0], rtol=0,
                               atol=1e-12)
    r3 = slip("sweep", "domain", "--synergy", "E1", "--axes", "x,y", "--grid", "7x7", "--out", out, "--resume",
              "--json")
    assert r3.returncode == 0, r3.stderr
    d3 = json.loads(r3.stdout)
    assert d3["run"]["wave0_tasks_run"] == 0 and d3["run"]["edges_tried"] == 0 and d3["in_domain"] == doc["in_domain"]
