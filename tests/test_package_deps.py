"""Every import of every package is declared in its package.xml (rosdep keys where they exist)."""

import ast
import os
import sys
import xml.etree.ElementTree as ET

import pytest
import yaml

from conftest import ROOT, WS

#: Python module -> rosdep key. Debian-packaged libraries use their rosdep keys; the pip-only ones use the
#: keys that ros2_ws/rosdep.yaml defines. ROS packages (rclpy, *_msgs, launch...) are their own keys.
KEYS = {
    "numpy": "python3-numpy", "scipy": "python3-scipy", "sklearn": "python3-sklearn", "numba": "python3-numba",
    "yaml": "python3-yaml", "tqdm": "python3-tqdm", "matplotlib": "python3-matplotlib",
    "jsonschema": "python3-jsonschema", "threadpoolctl": "python3-threadpoolctl", "psutil": "python3-psutil",
    "mcap": "python3-mcap-pip", "mcap_ros2": "python3-mcap-ros2-support-pip", "hdrh": "python3-hdrhistogram-pip",
    "imageio_ffmpeg": "python3-imageio-ffmpeg-pip", "dask": "python3-dask-distributed-pip", "zarr": "python3-zarr-pip",
    "mujoco": "python3-mujoco-core-pip",
}
PACKAGES = ("slip_core", "slip_sim_node", "slip_controller_node", "slip_bringup")


def _imports(pkg: str) -> set[str]:
    mods = set()
    for root, _, files in os.walk(os.path.join(ROOT, "src", pkg)):
        for f in files:
            if not f.endswith(".py") or f == "setup.py":  # setup.py runs at build time (ament_python)
                continue
            for n in ast.walk(ast.parse(open(os.path.join(root, f), encoding="utf-8").read())):
                if isinstance(n, ast.Import):
                    mods |= {a.name.split(".")[0] for a in n.names}
                elif isinstance(n, ast.ImportFrom) and n.level == 0 and n.module:
                    mods.add(n.module.split(".")[0])
    return {m for m in mods if m not in sys.stdlib_module_names and m != pkg}


def _depends(pkg: str, tags=("exec_depend", "depend")) -> set[str]:
    tree = ET.parse(os.path.join(ROOT, "src", pkg, "package.xml"))
    return {e.text.strip() for t in tags for e in tree.getroot().iter(t)}


@pytest.mark.parametrize("pkg", PACKAGES)
def test_every_import_is_an_exec_depend_of_its_package(pkg):
    missing = sorted(KEYS.get(m, m) for m in _imports(pkg) if KEYS.get(m, m) not in _depends(pkg))
    assert not missing, f"{pkg}/package.xml lacks <exec_depend> for {missing}"


def test_pip_only_keys_are_defined_for_rosdep_and_pinned():
    defined = yaml.safe_load(open(os.path.join(WS, "rosdep.yaml")))
    pins = {line.split("==")[0].strip().lower() for line in open(os.path.join(WS, "requirements.txt"))
            if "==" in line and not line.startswith("#")}
    used = set().union(*(_depends(p, ("exec_depend", "depend", "test_depend")) for p in PACKAGES))
    for key in sorted(k for k in used if k.endswith("-pip")):
        assert key in defined, f"{key} is not defined in ros2_ws/rosdep.yaml"
        for pip_name in defined[key]["debian"]["pip"]["packages"]:
            assert pip_name.lower() in pins, f"{pip_name} ({key}) is not pinned in requirements.txt"
