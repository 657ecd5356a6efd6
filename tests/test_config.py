"""The parameter YAML and the launch file name only parameters the nodes declare."""

import os

import yaml

from conftest import ROOT


def test_yaml_keys_are_declared_parameters():
    from slip_bringup.recorder import PARAMETERS as REC
    from slip_controller_node.node import PARAMETERS as CTL
    from slip_sim_node.node import PARAMETERS as SIM

    cfg = yaml.safe_load(open(os.path.join(ROOT, "src", "slip_bringup", "config", "slip.yaml")))
    assert set(cfg["/**/slip_sim"]["ros__parameters"]) <= {p[0] for p in SIM}
    assert set(cfg["/**/slip_controller"]["ros__parameters"]) <= {p[0] for p in CTL}
    assert set(cfg["/**/slip_recorder"]["ros__parameters"]) <= {p[0] for p in REC}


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
    for exe in ("slip_sim", "slip_controller", "slip_recorder", "slip_lifecycle"):
        assert f'executable="{exe}"' in src
        find_executable("slip_bringup" if exe in ("slip_recorder", "slip_lifecycle") else f"{exe}_node", exe)
    args = next(ast.literal_eval(n.value) for n in ast.walk(tree) if isinstance(n, ast.Assign)
                and getattr(n.targets[0], "id", "") == "ARGUMENTS")
    assert {a[0] for a in args} >= {"controller", "models_dir", "steps", "record", "bags_dir", "run_id"}
    assert all(len(a) == 3 and a[2] for a in args)  # every argument has a description
    for needle in ("LifecycleNode(", '"configure", "activate"', "OnProcessExit(target_action=bring_up",
                   '"autostart": False', "OnProcessExit(target_action=sim", "unique_bag_dir(",
                   '"expected_subscribers": 2 if record'):
        assert needle in src, needle


# The launch file's event flow runs for real, with `ros2 launch`, in tests/test_ros2_tools.py.


def test_every_option_of_every_verb_says_what_it_does():
    """`slip VERB --help` describes each option (its unit and default where it has them): none is left bare."""
    import argparse

    from slip_core.cli.main import build_parser

    bare = []

    def walk(parser, path):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    walk(sub, [*path, name])
            elif not isinstance(a, argparse._HelpAction) and not (a.help or "").strip():
                bare.append(f"{' '.join(path)} {'/'.join(a.option_strings) or a.dest}")

    walk(build_parser(), ["slip"])
    assert bare == []
