"""Helpers for tests that drive the stack with the real `ros2` command (ros2cli, launch, launch_ros).

Those tools are not wheels: ``SLIP_ROS2_TOOLS=DIR ros2_ws/bootstrap`` adds them (CI passes the project's
shared ros2-tools folder). Without them, ``require_ros2_tools()`` skips and names what is missing.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import signal
import subprocess
import time

import pytest

#: What the tests need, and where each comes from.
TOOLS = {"ros2": "ros2cli", "launch_ros": "launch_ros", "ros2launch": "ros2launch", "ros2lifecycle": "ros2lifecycle",
         "ros2param": "ros2param", "composition_interfaces": "composition_interfaces (built from source)"}


def missing_tools() -> list[str]:
    """Return the tools of TOOLS that this environment lacks."""
    out = []
    for name, what in TOOLS.items():
        found = shutil.which(name) if name == "ros2" else importlib.util.find_spec(name) is not None
        if not found:
            out.append(what)
    return out


def require_ros2_tools() -> None:
    """Skip the calling test, naming the missing tools, unless the real ros2 tools are installed."""
    missing = missing_tools()
    if missing:
        pytest.skip(f"needs the real ROS 2 tools, missing: {', '.join(missing)} "
                    "(add them with SLIP_ROS2_TOOLS=DIR ros2_ws/bootstrap)")


def ros2(*args: str, timeout: float = 60.0, check: bool = False) -> subprocess.CompletedProcess:
    """Run `ros2 ARGS` at the lowest CPU priority (a user's shell must not starve the control loop); return it.

    The verbs use the ros2 daemon, as a user's do; ``stop_daemon()`` ends it after the tests.
    """
    cmd = ["nice", "-n", "19", "ros2", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
    if check and r.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} exited {r.returncode}:\n{r.stdout}\n{r.stderr}")
    return r


def stop_daemon() -> None:
    """Stop the ros2 daemon of this ROS_DOMAIN_ID (started by the first verb that needed the graph)."""
    subprocess.run(["ros2", "daemon", "stop"], capture_output=True, timeout=60, stdin=subprocess.DEVNULL)


def retry(fn, timeout: float = 30.0, every: float = 0.5):
    """Call fn until it returns a truthy value (returned) or timeout passes (AssertionError with the last value)."""
    end = time.monotonic() + timeout
    last = None
    while time.monotonic() < end:
        last = fn()
        if last:
            return last
        time.sleep(every)
    raise AssertionError(f"not reached within {timeout} s; last: {last!r}")


class RunningLaunch:
    """`ros2 launch slip_bringup demo.launch.py ARGS` in a process group of its own, its output in a file."""

    def __init__(self, tmp_path, **args: str) -> None:
        self.log = tmp_path / f"launch-{args.get('namespace', '') or 'root'}-{time.monotonic_ns()}.log"
        self.fh = open(self.log, "w", encoding="utf-8")  # noqa: SIM115 - closed in wait()
        argv = ["ros2", "launch", "slip_bringup", "demo.launch.py", *(f"{k}:={v}" for k, v in args.items())]
        self.proc = subprocess.Popen(argv, stdout=self.fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True, cwd=str(tmp_path))

    def output(self) -> str:
        """Return what the launch printed so far."""
        if not self.fh.closed:
            self.fh.flush()
        return self.log.read_text(encoding="utf-8", errors="replace")

    def wait_for(self, pattern: str, timeout: float = 120.0) -> re.Match:
        """Wait until the output matches pattern; AssertionError (with the output) if the launch ends first."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = re.search(pattern, self.output())
            if m:
                return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        raise AssertionError(f"launch output never matched {pattern!r}:\n{self.output()[-4000:]}")

    def interrupt(self) -> None:
        """Ctrl-C: SIGINT to the launch's process group, as a terminal sends it."""
        os.killpg(self.proc.pid, signal.SIGINT)

    def wait(self, timeout: float = 120.0) -> int:
        """Wait for the launch to exit (killing its group after timeout); return its exit code."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            raise AssertionError(f"launch did not exit within {timeout} s:\n{self.output()[-4000:]}") from None
        finally:
            self.fh.close()

    def stop(self) -> None:
        """End the launch if it still runs (test clean-up)."""
        if self.proc.poll() is None:
            self.interrupt()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        if not self.fh.closed:
            self.fh.close()
