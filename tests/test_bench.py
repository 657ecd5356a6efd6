"""`slip bench` as a package: one registry of sections, typed options, and a section run end to end from the CLI."""

import json
import subprocess
import sys
from argparse import Namespace

from slip_core.cli.main import build_parser
from slip_core.reports.bench import SECTIONS, BenchOptions


def _slip(*args):
    return subprocess.run([sys.executable, "-m", "slip_core", *args], capture_output=True, text=True, timeout=600)


def test_every_registered_section_is_named_in_the_help_and_runs_with_typed_options():
    bench = build_parser()._subparsers._group_actions[0].choices["bench"]
    only = next(a for a in bench._actions if a.dest == "only").help
    assert all(name in only for name in SECTIONS)
    assert {n for n, s in SECTIONS.items() if s.starts_ros} == {"ros", "recording", "startup", "soak"}
    args = bench.parse_args(["--ros-steps", "300", "--ros-runs", "nlqr-p2,deadbeat", "--startup-runs", "2"])
    opts = BenchOptions.from_args(Namespace(**vars(args)))
    assert opts == BenchOptions(ros_steps=300, ros_runs=("nlqr-p2", "deadbeat"), startup_runs=2)


def test_an_unknown_section_is_one_line_naming_the_known_ones():
    r = _slip("bench", "--only", "nope")
    assert r.returncode != 0 and "unknown bench section(s) ['nope']; known:" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_the_surrogate_section_gives_ordered_percentiles_per_model():
    r = _slip("bench", "--only", "surrogate", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)["surrogate"]
    for name in ("p2", "gp", "nn"):
        for kind in ("per_point_batch64", "single_call"):
            t = res[f"{name}_{kind}"]
            assert 0 < t["p50"] <= t["p90"] <= t["p99"] <= t["max"] and t["unit"] == "us"
    ab = res["nn_activations_ab"]  # float32 against float64 activations: the outputs within the stated bound
    assert all(0 <= d <= b for d, b in zip(ab["max_output_difference"], ab["nn_error_bound"], strict=True))
    assert ab["float32_activations"]["n"] == ab["float64_activations"]["n"] > 0


def test_the_floor_is_noisy_when_the_hypervisor_steals_or_the_busy_loop_freezes():
    from collections import namedtuple

    from slip_core.reports.bench.machine import STEAL_NOISY, steal_share
    from slip_core.reports.bench.ros import _floor_verdict

    cpu = namedtuple("scputimes", "user system idle steal")  # psutil.cpu_times()'s fields, a few of them
    assert steal_share(cpu(10, 2, 80, 8), cpu(16, 3, 86, 13)) == 5 / 18  # stolen s over all CPU s between them
    assert steal_share(cpu(1, 1, 1, 1), cpu(1, 1, 1, 1)) == 0.0  # no time passed
    quiet = _floor_verdict({"machine_floor": {"freeze_max_ms": 4.1, "steal_share": STEAL_NOISY / 2}})
    assert quiet["quiet"] and quiet["verdict"].startswith("quiet")
    stolen = _floor_verdict({"machine_floor": {"freeze_max_ms": 4.1, "steal_share": 0.07}})
    assert not stolen["quiet"] and "stole 7.0 % of CPU time" in stolen["verdict"] and "freeze" not in stolen["verdict"]
    both = _floor_verdict({"machine_floor": {"freeze_max_ms": 12.0, "steal_share": 0.07}})
    assert "12 ms freeze" in both["verdict"] and "stole" in both["verdict"]


def test_each_run_is_judged_against_its_own_steal_share_as_well_as_the_floor():
    from slip_core.reports.bench.machine import STEAL_NOISY
    from slip_core.reports.bench.ros import judge_targets

    out = {"machine": {"verdict": "quiet: the targets apply as stated"},
           "transport_round_trip_after_idle_0.3s": {"p99": 3.5},
           "nlqr-nn/busy_poll/record": {"latency_p99_ms": 6.0, "latency_max_ms": 12.0, "steal_share": STEAL_NOISY / 4,
                                        "stages_ms": {"sim_timer": {"p99": 0.8}}},
           "deadbeat/busy_poll/record": {"latency_p99_ms": 9.0, "latency_max_ms": 12.0, "steal_share": 0.076,
                                         "stages_ms": {"sim_timer": {"p99": 3.0}}}}
    v = judge_targets(out)
    nn, db = v["nlqr-nn/busy_poll/record"], v["deadbeat/busy_poll/record"]
    assert nn["floor_during_run"] == "quiet" and nn["latency_p99_over_idle_round_trip_p99"]["met"]
    assert nn["sim_timer_p99_ms"]["met"] and not db["sim_timer_p99_ms"]["met"]
    assert db["floor_during_run"].startswith("noisy (the hypervisor stole 7.6 % of CPU time)")
