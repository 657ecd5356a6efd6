"""slip_recorder: records topics into a rosbag2 MCAP bag (slip_core.io.bags), as ``ros2 bag record`` does.

Topics are chosen by list (``topics``) or regular expression (``topic_regex``, ``exclude_regex``); with
neither, every topic is recorded (``ros2 bag record -a``), or, for a recorder started in a namespace
(``-r __ns:=/hopper1``), every topic under that namespace: one hopper's bag holds that hopper only.  The
recorder discovers them on the graph: for each new topic it reads the QoS its publishers offer and the type
hash (RIHS01) from the graph, writes them to the channel and metadata.yaml, and subscribes with a QoS that
matches every publisher (reliable and transient-local only when all of them are).  Callbacks are raw
(serialized), so recording never deserializes and never blocks the control loop; a timer flushes the open
chunk every ``flush_period`` seconds, so a crash or ``kill -9`` loses at most that much (plus one batch).

With ``drain_period`` > 0 (the default) the recorder does not wake for each message: it sleeps, then takes in one
batch all that DDS has queued for it (slip_core.runtime.spin.DrainSchedule: mid-way between apexes once they
come). DDS stamps each message as it arrives, so the bag is the same; what changes is that the recorder's Python
no longer runs at the moment an apex is being answered. A stop (SIGINT, SIGTERM) takes the last batch before the
bag closes.
"""

from __future__ import annotations

import importlib
import json
import os
import re
import select
import signal
import sys
import time

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ShutdownException, SingleThreadedExecutor, TimeoutException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions, install_signal_handlers

from slip_core.artifacts.files import default_models_dir
from slip_core.io.bags import BagWriter
from slip_core.runtime import topics
from slip_core.runtime.monitoring import freeze_heap, ignore_further_interrupts, stopped_by_shutdown
from slip_core.runtime.realtime import run_in_background
from slip_core.runtime.spin import DrainSchedule, PollBackoff
from slip_core.runtime.topics import DEMO_TOPIC_REGEX

PARAMETERS = [
    ("bag_dir", "", ParameterDescriptor(description="bag directory to create (must not exist)")),
    ("run_id", "", ParameterDescriptor(description="run identifier, stored as metadata")),
    ("run_parameters", "{}", ParameterDescriptor(description="JSON of the run's parameters, stored")),
    ("models_dir", default_models_dir(),
     ParameterDescriptor(description="models directory whose manifest is stored with the bag")),
    ("topics", Parameter.Type.STRING_ARRAY, ParameterDescriptor(
        description="record exactly these topics (default: all, or those matching topic_regex; in a namespace, "
                    "the topics under it)")),
    ("topic_regex", "", ParameterDescriptor(
        description=f"record the topics matching this regular expression (the demo: {DEMO_TOPIC_REGEX})")),
    ("exclude_regex", "", ParameterDescriptor(description="never record topics matching this expression")),
    ("ready_path", "", ParameterDescriptor(
        description="write this file once /slip/touchdown_command is subscribed with a matched publisher "
                    "(launch ordering)")),
    ("discovery_period", 0.05, ParameterDescriptor(
        description="look for new topics on the graph this often while topics appear, s",
        floating_point_range=[FloatingPointRange(from_value=0.01, to_value=10.0, step=0.0)])),
    ("discovery_max_period", 1.0, ParameterDescriptor(
        description="after looks that found nothing new, back off (doubling) to one look per this many s; "
                    "a new topic is recorded at most this late. The look's timer follows the backoff: each "
                    "wake-up of the executor costs ~1.4 ms of Python here, whatever the look finds "
                    "(0.05: twenty wake-ups a second, the default until session 24)",
        floating_point_range=[FloatingPointRange(from_value=0.01, to_value=60.0, step=0.0)])),
    ("nice", 10, ParameterDescriptor(
        description="lower this process's CPU priority by this much (os.nice): the control loop "
                    "comes first when the cores are busy",
        integer_range=[IntegerRange(from_value=0, to_value=19, step=1)])),
    ("sched_idle", True, ParameterDescriptor(
        description="run every thread of the recorder under SCHED_IDLE: it never preempts a node when it wakes "
                    "(nice alone does not promise that), and it ranks below the nodes of its own session (one "
                    "scheduling group under the kernel's autogroup; `slip demo` and `ros2 launch` start them in "
                    "one); false: the normal scheduler at `nice`")),
    ("drain_period", 0.25, ParameterDescriptor(
        description="> 0: sleep, then take all that DDS has queued in one batch, once per apex period mid-way "
                    "between apexes once the apex topic is recorded, every this many s before that (the default "
                    "since session 25); 0: take each message as it arrives (the executor wakes for every one, "
                    "~1 ms of Python each, at the moment an apex is being answered). Reception stamps come from "
                    "DDS: the bag is the same",
        floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1.0, step=0.0)])),
    ("flush_period", 0.5, ParameterDescriptor(
        description="flush the open chunk this often, s (bounds what a crash loses)",
        floating_point_range=[FloatingPointRange(from_value=0.01, to_value=60.0, step=0.0)])),
]


def _duration(d) -> dict:
    sec, nsec = divmod(int(d.nanoseconds), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def offered_qos(q: QoSProfile) -> dict:
    """Return a publisher's QoS in rosbag2's version-9 metadata layout."""
    return {"history": q.history.name.lower(), "depth": int(q.depth), "reliability": q.reliability.name.lower(),
            "durability": q.durability.name.lower(), "deadline": _duration(q.deadline),
            "lifespan": _duration(q.lifespan), "liveliness": q.liveliness.name.lower(),
            "liveliness_lease_duration": _duration(q.liveliness_lease_duration),
            "avoid_ros_namespace_conventions": bool(q.avoid_ros_namespace_conventions)}


def matching_qos(offered: list[QoSProfile]) -> QoSProfile:
    """Return a subscription QoS compatible with every offered profile (rosbag2's adaptation)."""
    reliable = all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    depth = max([100] + [int(q.depth) for q in offered])
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def message_class(type_name: str):
    """Return the Python class of 'pkg/msg/Type'."""
    pkg, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


class Recorder(Node):
    """Writes every message of the selected topics to one bag."""

    def __init__(self) -> None:
        super().__init__("slip_recorder")
        self.declare_parameters("", PARAMETERS)
        g = lambda n: self.get_parameter(n).value  # noqa: E731
        bag_dir = g("bag_dir") or os.path.join("bags", g("run_id") or "run")
        meta = {"slip_run": {"run_id": g("run_id"), "parameters": g("run_parameters")}}
        manifest = os.path.join(g("models_dir"), "manifest.json")
        if os.path.isfile(manifest):
            with open(manifest, encoding="utf-8") as fh:
                meta["slip_models"] = {"manifest": fh.read()}
        topic_list = self.get_parameter_or("topics", Parameter("topics", Parameter.Type.STRING_ARRAY, [])).value
        self.only = set(topic_list or [])
        ns = self.get_namespace().rstrip("/")
        default = "" if self.only or not ns else "^" + re.escape(ns) + "/"  # a namespace records its own topics
        self.include = re.compile(g("topic_regex") or default) if g("topic_regex") or default else None
        self.exclude = re.compile(g("exclude_regex")) if g("exclude_regex") else None
        self.bag = BagWriter(bag_dir, meta)
        self.subs = {}
        self.skipped: dict[str, str] = {}
        self.drain = DrainSchedule(g("drain_period")) if g("drain_period") > 0 else None
        self.batches = 0  # batches taken (drain_period > 0)
        self.discovery = PollBackoff(g("discovery_period"), max(g("discovery_period"), g("discovery_max_period")))
        self._discovery_timer = self.create_timer(self.discovery.interval, self._look)
        self._look()
        self.create_timer(g("flush_period"), self.bag.flush)
        self.ready_path = g("ready_path")
        if self.ready_path:
            self._ready_timer = self.create_timer(0.05, self._check_ready)
        what = sorted(self.only) if self.only else (self.include.pattern if self.include else "all topics")
        self.get_logger().info(f"recording {what} to {bag_dir}")

    def wanted(self, topic: str) -> bool:
        """Return True when the topic is selected for recording."""
        if self.exclude is not None and self.exclude.search(topic):
            return False
        if self.only:
            return topic in self.only
        return self.include is None or bool(self.include.search(topic))

    def _look(self) -> None:
        """Look for new topics, then wake for the next look only when the backoff says so.

        The wake-up, not the graph query, is what a settled recorder spends: a timer left at 50 ms woke the
        executor twenty times a second (~1.4 ms of Python each, 3 % of a core), and each one that fell on an
        apex took the core from the controller's solve for that long (session 24's scheduler trace).
        """
        period = round(self.discovery.looked(self._discover()) * 1e9)
        if self._discovery_timer.timer_period_ns != period:
            self._discovery_timer.timer_period_ns = period
            self._discovery_timer.reset()

    def _discover(self) -> bool:
        """Subscribe to every new wanted topic that has a publisher; return True if there was one.

        A topic with subscribers only (nobody publishes ``lane_change`` in most runs) does not count: it
        would hold the backoff at its fastest for the whole run.
        """
        found = False
        for topic, types in self.get_topic_names_and_types():
            if topic in self.subs or topic in self.skipped or not self.wanted(topic):
                continue
            pubs = self.get_publishers_info_by_topic(topic)
            if not pubs:
                continue  # the QoS to match is known once a publisher exists
            type_name = types[0]
            try:
                cls = message_class(type_name)
                self.bag.add_topic(topic, type_name, [offered_qos(p.qos_profile) for p in pubs],
                                   type_hash=str(pubs[0].topic_type_hash))
            except Exception as e:  # noqa: BLE001 - an unknown type is skipped, named once, never fatal
                self.skipped[topic] = str(e)
                self.get_logger().warning(f"not recording {topic} ({type_name}): {e}")
                continue
            qos = matching_qos([p.qos_profile for p in pubs])
            self.subs[topic] = self.create_subscription(cls, topic, self._cb(topic), qos, raw=True)
            found = True
        return found

    def _check_ready(self) -> None:
        # the controller's commands are what a too-early start would lose: wait for its publisher
        sub = self.subs.get(self.resolve_topic_name(topics.TOUCHDOWN_COMMAND))
        if sub is not None and sub.get_publisher_count() > 0:
            with open(self.ready_path, "w", encoding="ascii") as fh:
                fh.write("ready\n")
            self._ready_timer.cancel()

    def _cb(self, topic: str):
        def cb(data: bytes, info) -> None:
            self.bag.write(topic, data, int(info["received_timestamp"]), int(info["source_timestamp"]))

        def apex_cb(data: bytes, info) -> None:
            cb(data, info)
            self.drain.heard(int(info["received_timestamp"]) * 1e-9)
        apex = self.drain is not None and topic == self.resolve_topic_name(topics.APEX_STATE)
        return apex_cb if apex else cb

    def record_in_batches(self, ex: SingleThreadedExecutor, stop: StopRequest) -> None:
        """Sleep until the drain schedule's next batch, take it, and so on until a stop is requested; a stop at any
        moment still gets one batch after it."""
        while rclpy.ok():
            now = time.time()  # the clock DDS stamps receptions with
            stop.sleep(max(0.0, self.drain.next_at(now) - now))
            self.take_batch(ex)
            if stop.requested:
                return

    def take_batch(self, ex: SingleThreadedExecutor) -> int:
        """Run the ready timers and take every message DDS has queued, never waiting; return how many ran.

        A wait set reports a subscription ready once however many messages it holds (rclcpp#2655: one message
        per subscription per wait, and with Fast DDS the next wait at once does not see the rest), so after the
        executor's pass each subscription is taken until it is empty, with its handle's take_message as rclpy's
        wait_for_message takes one.
        """
        self.batches += 1
        n = run_ready_callbacks(ex)
        for sub in list(self.subs.values()):
            while True:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
                if taken is None:
                    break
                sub.callback(*taken)
                n += 1
        return n


class StopRequest:
    """From its creation on, SIGINT and SIGTERM only ask the recorder to stop, whatever it is doing then (starting,
    sleeping, taking a batch): the context stays up for the last batch, and a signal early in the start-up is no
    KeyboardInterrupt escaping before the bag can close."""

    def __init__(self) -> None:
        self.signals: list[int] = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda signum, _frame: self.signals.append(signum))
        self._woken, self._wake = os.pipe()  # the signal's byte (set_wakeup_fd) ends a sleep at once, as in asyncio
        os.set_blocking(self._wake, False)
        signal.set_wakeup_fd(self._wake)

    @property
    def requested(self) -> bool:
        """Return True once a stop signal has come."""
        return bool(self.signals)

    def sleep(self, seconds: float) -> None:
        """Sleep ``seconds`` s, or until a stop signal comes."""
        if not self.signals:
            select.select([self._woken], [], [], seconds)

    def close(self) -> None:
        """Stop ending sleeps (the signal handlers stay: they only record)."""
        signal.set_wakeup_fd(-1)
        os.close(self._woken)
        os.close(self._wake)


def run_ready_callbacks(ex: SingleThreadedExecutor) -> int:
    """Run every callback the executor finds ready, never waiting; return how many ran."""
    n = 0
    while True:
        try:
            handler, _, _ = ex.wait_for_ready_callbacks(timeout_sec=0.0)
        except (TimeoutException, ShutdownException):
            return n
        handler()
        if handler.exception() is not None:
            raise handler.exception()
        n += 1


def main(args: list[str] | None = None) -> int:
    """Record until shut down; close the bag cleanly on SIGINT."""
    # rclpy's handlers would shut the context down at SIGINT: a batch recorder keeps it up for its last batch
    rclpy.init(args=args if args is not None else sys.argv, signal_handler_options=SignalHandlerOptions.NO)
    stop = StopRequest()
    try:
        node = Recorder()
    except (ValueError, OSError) as e:
        print(f"slip_recorder: error: {e}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    os.nice(int(node.get_parameter("nice").value))
    if node.get_parameter("sched_idle").value:
        try:
            node.get_logger().info(f"scheduling: {run_in_background()}")
        except OSError as e:  # a sandbox that refuses the policy: record anyway, at nice
            node.get_logger().warning(f"scheduling: SCHED_IDLE refused ({e.strerror}); recording at nice "
                                      f"{node.get_parameter('nice').value}")
    freeze_heap()
    if node.drain is None:  # the executor's wait must wake at a signal: rclpy's handlers, from here on
        stop.close()
        install_signal_handlers(SignalHandlerOptions.ALL)
    try:
        if node.drain is not None:
            node.record_in_batches(ex, stop)
        elif not stop.requested:  # (a stop before rclpy's handlers: nothing to spin for)
            ex.spin()
    except BaseException as e:  # noqa: BLE001 - a stop by signal in any of its forms is clean; anything else is not
        if not stopped_by_shutdown(e, rclpy.ok):
            raise
    finally:
        ignore_further_interrupts()
        if node.drain is not None:
            stop.close()
        node.bag.close()
        print(json.dumps({"bag": node.bag.dir, "messages": {t: v.count for t, v in node.bag.topics.items()},
                          "batches": node.batches}))
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
