"""Launch the stack on a full ROS 2 install: ``ros2 launch slip_bringup demo.launch.py [steps:=200] ...``.

The controller is a managed node: the launch configures it (load, verify, warm up), activates it, and
only then starts the simulator. slip_lifecycle makes both transitions, sending a request again that was
lost. A controller that refuses to configure shuts the launch down, one that does not answer within
``configure_timeout`` s ends it with exit 1, and so does the simulator's exit (``steps:=N``) or the
controller's (exit 0). Each run records into a bag directory of
its own (``bags/<run_id>``), with the run id and the launch arguments stored in the bag. The models come
from slip_bringup's share, so the launch works from any directory. Without ros2launch (ROS 2 from
PyPI), ``slip demo`` starts the same executables in the same order.
"""

import json
import os
import time

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import (
    DeclareLaunchArgument,
    ExecuteProcess,
    LogInfo,
    OpaqueFunction,
    RegisterEventHandler,
    Shutdown,
)
from launch.event_handlers import OnProcessExit
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.substitutions import ExecutableInPackage

from slip_core.io.bags import unique_bag_dir
from slip_core.runtime.topics import normalize_namespace, recording_regex

#: (name, default, description) of every launch argument.
ARGUMENTS = (
    ("controller", "nlqr-p2", "controller name (slip eval lists them; 3D: deadbeat, nlqr-p2-3d, nlqr-nn-3d)"),
    ("model", "2d", "2d (Bhounsule et al.) or 3d (Carver et al. sprinter)"),
    ("models_dir", "", "models directory (default: $SLIP_MODELS, else the models installed with slip_bringup)"),
    ("steps", "0", "stop after this many steps and shut the launch down (0 = run until Ctrl-C)"),
    ("record", "true", "record the run into a bag (true or false)"),
    ("bags_dir", "bags", "directory that receives one bag directory per run"),
    ("run_id", "", "run identifier stamped on every message and the bag's name (default: launch-<time>)"),
    ("real_time_factor", "1.0", "simulated seconds per wall second"),
    ("namespace", "", "ROS namespace of every node and topic (hopper1: /hopper1/slip/apex_state, "
                      "/hopper1/slip_controller); several hoppers share one ROS graph"),
    ("markers", "true", "publish /slip/markers (the hopper for Foxglove or RViz; config/foxglove_layout.json)"),
    ("configure_timeout", "120", "s for each of the controller's configure and activate; without an answer by "
                                 "then the launch stops with exit 1"),
)


def shutdown_once(reason: str) -> OpaqueFunction:
    """Return an action that shuts the launch down unless it is already shutting down.

    Every node's exit handler asks for a shutdown, and the first one's SIGINTs make the others exit
    too; launch emits each request, and launch_ros raises on the second ("Cannot shutdown a ROS
    adapter that is not running"), which made every run end with exit code 1.
    """
    return OpaqueFunction(function=lambda context: [] if context.is_shutdown else [Shutdown(reason=reason)])


def once(key: str, first: list, later=None) -> OpaqueFunction:
    """Return an action that yields ``first`` the first time it runs and ``later`` (or nothing) after."""
    fired: set[str] = set()

    def run(context):
        if key in fired:
            return [later] if later is not None else []
        fired.add(key)
        return first
    return OpaqueFunction(function=run)


def _setup(context):
    """Return the nodes and event handlers for the resolved arguments."""
    a = {name: LaunchConfiguration(name).perform(context) for name, _, _ in ARGUMENTS}
    share = get_package_share_directory("slip_bringup")
    params = os.path.join(share, "config", "slip.yaml")
    # the models installed with the package (ament_index), unless given or set by $SLIP_MODELS
    models = a["models_dir"] or os.environ.get("SLIP_MODELS") or os.path.join(share, "models")
    record = a["record"].lower() in ("true", "1", "yes")
    ns = normalize_namespace(a["namespace"])
    run_id = a["run_id"] or time.strftime("launch-%Y%m%d-%H%M%S")
    controller = LifecycleNode(
        package="slip_controller_node", executable="slip_controller", name="slip_controller", namespace=ns,
        parameters=[params, {"controller": a["controller"], "model": a["model"], "models_dir": models,
                             "autostart": False}], output="screen")
    sim = Node(
        package="slip_sim_node", executable="slip_sim", name="slip_sim", namespace=ns, output="screen",
        parameters=[params, {"steps": int(a["steps"]), "model": a["model"], "run_id": run_id,
                             "real_time_factor": float(a["real_time_factor"]),
                             "expected_subscribers": 2 if record else 1,
                             "markers": a["markers"].lower() in ("true", "1", "yes")}])
    actions = [controller]
    if record:
        actions.append(Node(
            package="slip_bringup", executable="slip_recorder", name="slip_recorder", namespace=ns, output="screen",
            parameters=[params, {"bag_dir": unique_bag_dir(a["bags_dir"], run_id), "run_id": run_id,
                                 "run_parameters": json.dumps({**a, "models_dir": models}, sort_keys=True),
                                 "models_dir": models, "topic_regex": recording_regex(ns)}]))

    target = f"{ns}/slip_controller"
    timeout = float(a["configure_timeout"])
    # configure + activate with slip_lifecycle, not launch_ros's ChangeState event: launch_ros sends each request
    # once and waits for its answer without a limit, and a request sent at first contact can be lost (CI met it)
    bring_up = ExecuteProcess(cmd=[ExecutableInPackage(executable="slip_lifecycle", package="slip_bringup"),
                                   target, "configure", "activate", "--timeout", f"{timeout:g}"],
                              name="slip_lifecycle", output="screen")

    def brought_up(event, context):
        """Start the simulator once the controller is active; stop the launch when it could not be made so."""
        if context.is_shutdown:
            return []
        if event.returncode == 0:
            return [LogInfo(msg="controller active"), sim]
        if event.returncode == 1:
            return [shutdown_once("the controller refused to configure (see its log)")]
        raise RuntimeError(f"the controller {target} was not made active within {timeout:g} s: it did not answer "
                           "its lifecycle requests (slip_lifecycle's line above says which)")

    actions += [
        bring_up,
        RegisterEventHandler(OnProcessExit(target_action=bring_up, on_exit=brought_up)),
        # a later `ros2 lifecycle set ... activate` only resumes answering: it starts nothing
        RegisterEventHandler(OnStateTransition(target_lifecycle_node=controller, start_state="activating",
                                               goal_state="active",
                                               entities=[once("start", [], LogInfo(msg="controller active again"))])),
        RegisterEventHandler(OnProcessExit(target_action=sim, on_exit=[shutdown_once("the simulator finished")])),
        RegisterEventHandler(OnProcessExit(target_action=controller,
                                           on_exit=[shutdown_once("the controller exited")])),
    ]
    return actions


def generate_launch_description() -> LaunchDescription:
    """Return the demo launch description."""
    return LaunchDescription([DeclareLaunchArgument(name, default_value=default, description=text)
                              for name, default, text in ARGUMENTS] + [OpaqueFunction(function=_setup)])
