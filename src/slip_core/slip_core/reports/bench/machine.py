"""Section machine: this machine's real-time floor without ROS (freezes, work after an idle gap, UDP round trip)."""

from __future__ import annotations

import os
import time

import numpy as np

from .options import BenchOptions
from .timing import after_idle, summary


def _fixed_work(data: np.ndarray) -> float:
    """A fixed amount of work touching memory (sort 20,000 numbers) and the interpreter (5,000 additions)."""
    acc = 0
    for i in range(5000):
        acc += i
    return float(np.sort(data)[0]) + acc


def _udp_echo(sock) -> None:
    while True:
        data, addr = sock.recvfrom(64)
        sock.sendto(data, addr)
        if data == b"q":
            return


#: A steal share above this (of all CPU time, machine-wide) makes a floor noisy: on a virtual machine the
#: hypervisor ran someone else on our cores for that share of the time.
STEAL_NOISY = 0.02


def steal_share(before, after) -> float:
    """Return the share (0..1) of all CPU time the hypervisor stole between two ``psutil.cpu_times()`` samples."""
    total = sum(after) - sum(before)
    return float((after.steal - before.steal) / total) if total > 0 else 0.0


#: The bursty background process of ``idle_burst_delay``: this long a burst, this often (a recorder's wake-up).
IDLE_BURST_S, IDLE_BURST_EVERY_S = 0.002, 0.1
#: Where it runs: alone (the floor), SCHED_IDLE in the measuring process's session, SCHED_IDLE in its own.
IDLE_BURST_CASES = ("alone", "idle, same session", "idle, own session")


def _busy_loop_gaps(seconds: float, threshold: float) -> list[float]:
    """Spin for ``seconds`` s; return every gap (s) longer than ``threshold`` s between two reads of the clock."""
    gaps = []
    t0 = last = time.perf_counter()
    while last - t0 < seconds:
        t = time.perf_counter()
        if t - last > threshold:
            gaps.append(t - last)
        last = t
    return gaps


def _idle_bursts(cpu: int, own_session: bool, stop) -> None:
    os.sched_setaffinity(0, {cpu})
    if own_session:
        os.setsid()  # a new session: its own scheduling group when the kernel's autogroup is on
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    while not stop.is_set():
        time.sleep(IDLE_BURST_EVERY_S)
        t = time.perf_counter()
        while time.perf_counter() - t < IDLE_BURST_S:
            pass


def idle_burst_delay(case: str, seconds: float = 5.0) -> dict:
    """Return how long a spinning SCHED_OTHER thread pinned to one core lost to a SCHED_IDLE process's bursts
    (``IDLE_BURST_S`` every ``IDLE_BURST_EVERY_S``) on the same core: ms lost per burst, as a share of the burst,
    and the longest gap (ms). "alone" runs no bursts: the floor (steal, interrupts)."""
    import multiprocessing

    before = os.sched_getaffinity(0)
    cpu = min(before)
    ctx = multiprocessing.get_context("fork")
    stop = ctx.Event()
    worker = None
    if case != "alone":
        worker = ctx.Process(target=_idle_bursts, args=(cpu, case.endswith("own session"), stop), daemon=True)
        worker.start()
    os.sched_setaffinity(0, {cpu})
    try:
        gaps = _busy_loop_gaps(seconds, 2e-4)
    finally:
        os.sched_setaffinity(0, before)
        stop.set()
        if worker is not None:
            worker.join(2.0)
    bursts = seconds / (IDLE_BURST_EVERY_S + IDLE_BURST_S)
    lost = float(np.sum(gaps)) / bursts
    return {"lost_ms_per_burst": round(1e3 * lost, 3), "lost_share_of_burst": round(lost / IDLE_BURST_S, 3),
            "longest_gap_ms": round(1e3 * max(gaps, default=0.0), 3)}


def bench_machine(seconds: float = 20.0, tasks: int = 100, gap: float = 0.3) -> dict:
    """Return this machine's real-time floor without ROS: scheduler freezes seen by a busy loop
    (count per minute above 5/20/50/100 ms), a fixed piece of work back to back and after a gait-like
    idle gap (and the slowdown), a raw UDP loopback round trip after the same gap (all ms), and the
    hypervisor's steal share of CPU time over all of it; and what a SCHED_IDLE process's bursts take from a
    normal thread on its core, in the same session and in its own (``idle_burst_delay``)."""
    import multiprocessing
    import socket

    import psutil

    from ...sweeps.progress import progress as tqdm

    cpu0 = psutil.cpu_times()
    g = np.array(_busy_loop_gaps(seconds, 0.002)) * 1e3
    per_min = 60.0 / seconds
    out: dict = {"busy_loop_seconds": seconds,
                 "freezes_per_minute": {f">{b}ms": float((g > b).sum() * per_min) for b in (5, 20, 50, 100)},
                 "freeze_max_ms": float(g.max()) if g.size else 0.0,
                 "frozen_share": float(g.sum() / (seconds * 1e3))}
    # the same work back to back and after the gait's idle gap: caches and the CPU go cold while it sleeps
    data = np.random.default_rng(0).random(20_000)
    hot, cold = after_idle(lambda: _fixed_work(data), tasks, gap)
    out["fixed_work_back_to_back"] = summary(hot, 1e3, "ms")
    out[f"fixed_work_after_idle_{gap}s"] = summary(cold, 1e3, "ms")
    out["after_idle_slowdown_p50"] = float(np.median(cold) / np.median(hot))
    srv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    srv.bind(("127.0.0.1", 0))
    echo = multiprocessing.get_context("fork").Process(target=_udp_echo, args=(srv,), daemon=True)
    echo.start()
    cli = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cli.settimeout(5.0)
    rtt = np.empty(tasks)
    try:
        for i in tqdm(range(tasks), desc="UDP round trip after idle", unit="ping"):
            time.sleep(gap)
            t = time.perf_counter()
            cli.sendto(b"x", srv.getsockname())
            cli.recvfrom(64)
            rtt[i] = time.perf_counter() - t
        cli.sendto(b"q", srv.getsockname())
    finally:
        echo.join(2.0)
        if echo.is_alive():
            echo.terminate()
        srv.close()
        cli.close()
    out[f"udp_round_trip_after_idle_{gap}s"] = summary(rtt, 1e3, "ms")
    # SCHED_IDLE is only below the normal threads of its own scheduling group (autogroup: its session), and under
    # EEVDF a burst that became eligible runs to the next tick even there
    out["sched_idle_bursts"] = {case: idle_burst_delay(case) for case in IDLE_BURST_CASES}
    out["steal_share"] = round(steal_share(cpu0, psutil.cpu_times()), 4)
    return out


def run(*, options: BenchOptions) -> dict:
    """Return the section's results (the options do not concern it)."""
    return bench_machine()
