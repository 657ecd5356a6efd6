"""The parameter YAML and the launch file name only parameters the nodes declare."""

import os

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


def test_launch_file_is_valid_python_naming_installed_executables():
    src = open(os.path.join(ROOT, "src", "slip_bringup", "launch", "demo.launch.py")).read()
    compile(src, "demo.launch.py", "exec")
    for exe in ("slip_sim", "slip_controller", "slip_recorder"):
        assert f'executable="{exe}"' in src
