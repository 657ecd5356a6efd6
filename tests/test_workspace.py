"""The workspace builds, installs where `ros2 run` looks, and messages cross processes intact."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from conftest import HELPERS, ROOT, WS

EXECUTABLES = [("slip_sim_node", "slip_sim"), ("slip_controller_node", "slip_controller"),
               ("slip_bringup", "slip_recorder"), ("slip_bringup", "slip_replay")]


def test_bootstrap_is_idempotent_and_fast():
    t0 = time.monotonic()
    r = subprocess.run([os.path.join(WS, "bootstrap")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "venv up to date" in r.stdout and "build up to date" in r.stdout
    assert time.monotonic() - t0 < 30


@pytest.mark.parametrize("pkg,exe", EXECUTABLES)
def test_executables_installed_where_ros2_run_looks(pkg, exe):
    path = os.path.join(WS, "install", pkg, "lib", pkg, exe)
    assert os.access(path, os.X_OK), path
    assert os.path.isfile(os.path.join(WS, "install", pkg, "share", "ament_index", "resource_index", "packages", pkg))


@pytest.mark.ros
@pytest.mark.parametrize("pkg,exe,params", [
    ("slip_sim_node", "slip_sim", ["-p", "steps:=1", "-p", "wait_for_controller:=60.0"]),
    ("slip_controller_node", "slip_controller", []),
    # an integer for a real-valued parameter, as ROS reads `:=60`: rclpy refuses it for a double ("expecting
    # type 'DOUBLE'"), and the controller died at start (issue 25's `diagnostics_period:=60`); the node takes 60.0
    ("slip_controller_node", "slip_controller", ["-p", "diagnostics_period:=60"]),
    ("slip_bringup", "slip_recorder", []),
])
def test_executables_start(tmp_path, pkg, exe, params):
    extra = ["-p", f"bag_dir:={tmp_path / 'bag'}"] if exe == "slip_recorder" else []
    p = subprocess.Popen([os.path.join(WS, "install", pkg, "lib", pkg, exe), "--ros-args", *params, *extra],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    lines = []
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end:
            line = p.stdout.readline()
            lines.append(line)
            if "ready" in line or "recording" in line:
                break
            assert p.poll() is None, "".join(lines)
        else:
            pytest.fail("no ready line: " + "".join(lines))
    finally:
        p.send_signal(signal.SIGINT)
        p.wait(20)


def test_packages_follow_ament_layout():
    for pkg in ("slip_sim_node", "slip_controller_node", "slip_bringup"):
        cfg = open(os.path.join(ROOT, "src", pkg, "setup.cfg")).read()
        assert f"script_dir=$base/lib/{pkg}" in cfg
        assert os.path.isfile(os.path.join(ROOT, "src", pkg, "resource", pkg))
        assert '<package format="3">' in open(os.path.join(ROOT, "src", pkg, "package.xml")).read()


@pytest.mark.ros
def test_every_message_type_round_trips_between_processes():
    py = sys.executable
    sub = subprocess.Popen([py, os.path.join(HELPERS, "roundtrip.py"), "sub"], stdout=subprocess.PIPE, text=True)
    pub = subprocess.Popen([py, os.path.join(HELPERS, "roundtrip.py"), "pub"], stdout=subprocess.PIPE, text=True)
    try:
        sent = json.loads(pub.stdout.readline())
        got = json.loads(sub.communicate(timeout=60)[0])
    finally:
        pub.kill()
        pub.wait()
    assert set(got) == {"apex", "command", "outcome"}
    assert got == sent  # every field, nested header and times included


def test_slip_core_never_imports_rclpy():
    code = ("import importlib, pkgutil, sys, slip_core\n"
            "mods = [m.name for m in pkgutil.walk_packages(slip_core.__path__, 'slip_core.')]\n"
            "assert len(mods) > 40, mods\n"
            "[importlib.import_module(m) for m in mods if not m.endswith('__main__')]\n"
            "assert 'rclpy' not in sys.modules, 'rclpy imported'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


#: What the controller node must not load for a closed-form or surrogate controller: the trainer,
#: scikit-learn, plotting, progress bars, scipy.stats (Sobol designs).
OFFLINE_MODULES = ("sklearn", "tqdm", "matplotlib", "scipy.stats", "slip_core.learning", "slip_core.reports")


@pytest.mark.parametrize("controller", ["dlqr", "nlqr-p2", "deadbeat"])
def test_controller_node_import_closure_holds_no_offline_module(controller, models_dir):
    code = ("import sys\n"
            "from slip_controller_node import node\n"
            "from slip_core.control.factory import make_controller\n"
            "from slip_core.physics.params import PAPER_2D\n"
            f"ctl = make_controller({controller!r}, {models_dir!r}, PAPER_2D)\n"
            "ctl.solve([2.5, 1.075])\n"
            f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {OFFLINE_MODULES!r} "
            f"or any(m == o or m.startswith(o + '.') for o in {OFFLINE_MODULES!r}))\n"
            "assert 'rclpy' in sys.modules\n"
            "print(len(sys.modules)); assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]


def _mini_workspace(tmp_path):
    ws = tmp_path / "ros2_ws"
    (ws / "tools").mkdir(parents=True)
    for f in ("bootstrap", "requirements.lock", "tools/fix_cmake_paths.py", "tools/build_inputs.py"):
        shutil.copy2(os.path.join(WS, f), ws / f)
    (tmp_path / "src").mkdir()
    return ws


def test_bootstrap_reports_missing_python(tmp_path):
    ws = _mini_workspace(tmp_path)
    r = subprocess.run([str(ws / "bootstrap")], capture_output=True, text=True,
                       env={**os.environ, "SLIP_PYTHON": "/bin/false"})
    assert r.returncode == 1
    assert r.stderr.count("\n") == 1 and "not Python 3.11" in r.stderr
    assert not (ws / ".venv").exists()


def test_bootstrap_without_package_index_fails_cleanly(tmp_path):
    ws = _mini_workspace(tmp_path)
    env = {**os.environ, "PIP_CONFIG_FILE": os.devnull, "PIP_INDEX_URL": "http://127.0.0.1:9/simple",
           "PIP_EXTRA_INDEX_URL": "", "PIP_FIND_LINKS": "", "PIP_RETRIES": "0", "PIP_TIMEOUT": "2"}
    r = subprocess.run([str(ws / "bootstrap")], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 1
    assert "pip could not install requirements.lock" in r.stderr and "network" in r.stderr
    assert not (ws / ".venv").exists() and not (ws / ".venv.partial").exists()  # nothing half-built left


def test_bootstrap_repairs_broken_venv_marker(tmp_path):
    """A venv whose python is gone is detected as broken (not trusted because of its stamp)."""
    ws = _mini_workspace(tmp_path)
    (ws / ".venv" / "bin").mkdir(parents=True)
    (ws / ".venv" / ".slip-lock").write_text(open(os.path.join(WS, ".venv", ".slip-lock")).read())
    env = {**os.environ, "PIP_CONFIG_FILE": os.devnull, "PIP_INDEX_URL": "http://127.0.0.1:9/simple",
           "PIP_EXTRA_INDEX_URL": "", "PIP_FIND_LINKS": "", "PIP_RETRIES": "0", "PIP_TIMEOUT": "2"}
    r = subprocess.run([str(ws / "bootstrap")], capture_output=True, text=True, env=env, timeout=300)
    assert "is broken" in r.stdout
    assert r.returncode == 1  # and then it cannot reinstall without an index, and says so
    assert not (ws / ".venv.partial").exists()


def test_scipy_stats_is_imported_only_in_the_offline_layers():
    """import-linter can forbid only top-level external packages, so scipy.stats (Sobol designs) is checked here,
    on the source: only learning and sweeps, never the run-time path, may import it."""
    import ast

    pkg = os.path.join(ROOT, "src", "slip_core", "slip_core")
    offenders = []
    for d, _, files in os.walk(pkg):
        for f in files:
            path = os.path.join(d, f)
            if not f.endswith(".py") or os.path.relpath(path, pkg).startswith(("learning", "sweeps")):
                continue
            for node in ast.walk(ast.parse(open(path, encoding="utf-8").read())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                         [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
                         if isinstance(node, ast.ImportFrom) else [])
                if any(n == "scipy.stats" or n.startswith("scipy.stats.") for n in names):
                    offenders.append(os.path.relpath(path, pkg))
    assert offenders == []
