"""The parameter YAML and the launch file name only parameters the nodes declare."""

import os

import pytest
import yaml

from conftest import ROOT


def test_yaml_keys_are_declared_parameters():
    from slip_bringup.recorder import PARAMETERS as REC
    from slip_controller_node.node import PARAMETERS as CTL
    from slip_sim_node.node import PARAMETERS as SIM

    cfg = yaml.safe_load(open(os.path.join(ROOT, "src", "slip_bringup", "config", "slip.yaml")))
    assert set(cfg["slip_sim"]["ros__parameters"]) <= {p[0] for p in SIM}
    assert set(cfg["slip_controller"]["ros__parameters"]) <= {p[0] for p in CTL}
    assert set(cfg["slip_recorder"]["ros__parameters"]) <= {p[0] for p in REC}


def test_every_declared_parameter_has_a_description():
    from slip_bringup.recorder import PARAMETERS as REC
    from slip_controller_node.node import PARAMETERS as CTL
    from slip_sim_node.node import PARAMETERS as SIM

    for name, _, desc in SIM + CTL + REC:
        assert desc.description, name


LAUNCH_FILE = os.path.join(ROOT, "src", "slip_bringup", "launch", "demo.launch.py")


def test_launch_file_is_valid_python_naming_installed_executables_and_describing_every_argument():
    """The check that runs without ros2launch (not a wheel): the file compiles, names the installed
    executables, describes every argument, and drives the controller as a managed node."""
    import ast

    from slip_core.io.launcher import find_executable

    src = open(LAUNCH_FILE).read()
    tree = ast.parse(src)
    compile(src, "demo.launch.py", "exec")
    for exe in ("slip_sim", "slip_controller", "slip_recorder"):
        assert f'executable="{exe}"' in src
        find_executable("slip_bringup" if exe == "slip_recorder" else f"{exe}_node", exe)  # installed
    args = next(ast.literal_eval(n.value) for n in ast.walk(tree) if isinstance(n, ast.Assign)
                and getattr(n.targets[0], "id", "") == "ARGUMENTS")
    assert {a[0] for a in args} >= {"controller", "models_dir", "steps", "record", "bags_dir", "run_id"}
    assert all(len(a) == 3 and a[2] for a in args)  # every argument has a description
    for needle in ("LifecycleNode(", "TRANSITION_CONFIGURE", "TRANSITION_ACTIVATE", '"autostart": False',
                   "OnProcessExit(target_action=sim", "unique_bag_dir(", '"expected_subscribers": 2 if record'):
        assert needle in src, needle


def test_the_launch_file_runs_when_ros2launch_is_installed(tmp_path):
    """On a full ROS 2 install (launch, launch_ros, ros2launch): 5 steps, then the launch shuts itself down."""
    pytest.importorskip("launch_ros", reason="launch_ros is not a wheel: the static check above runs instead")
    from launch import LaunchService
    from launch.actions import IncludeLaunchDescription
    from launch.launch_description_sources import PythonLaunchDescriptionSource

    from slip_core.io.bags import read_bag

    ls = LaunchService()
    ls.include_launch_description(IncludeLaunchDescription(
        PythonLaunchDescriptionSource(LAUNCH_FILE),
        launch_arguments={"steps": "5", "bags_dir": str(tmp_path), "real_time_factor": "4.0"}.items()))
    assert ls.run() == 0
    (bag,) = os.listdir(tmp_path)
    assert len(read_bag(os.path.join(tmp_path, bag)).messages["/slip/step_outcome"]) == 5
