"""Bags in the rosbag2 MCAP layout, readable by an independent library, robust to crashes."""

import json
import os
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
import yaml
from ros_tools import demo, kill_at, start_stack

from conftest import HELPERS
from slip_core.io.bags import BagError, BagWriter, read_bag, unique_bag_dir
from slip_core.reports.run_report import analyze

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    # lockstep with 10x the deadline (real_time_factor 0.1): a fixture for the bag tools, not a timing test
    s = demo(tmp_path_factory.mktemp("rec"), steps=12, lockstep=True, record=True, real_time_factor=0.1)
    assert s["steps"] == 12
    return s["bag"]


def test_independent_reader_sees_topics_counts_types_and_values(bag):
    from rosbags.highlevel import AnyReader

    ours = read_bag(bag)
    with AnyReader([Path(bag)]) as r:
        conns = {c.topic: c for c in r.connections}
        assert conns["/slip/apex_state"].msgtype == "slip_msgs/msg/ApexState"
        assert conns["/slip/step_outcome"].msgcount == 12
        assert conns["/slip/touchdown_command"].msgcount == 12
        assert conns["/diagnostics"].msgtype == "diagnostic_msgs/msg/DiagnosticArray"
        outs = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=[conns["/slip/step_outcome"]])]
    assert [o.step for o in outs] == list(range(12))
    mine = ours.messages["/slip/step_outcome"]
    for a, b in zip(outs, mine):
        assert (a.next_vx, a.next_z, a.touchdown_angle, a.controller) == (b.next_vx, b.next_z, b.touchdown_angle,
                                                                          b.controller)


def test_metadata_yaml_has_what_ros2_bag_info_needs(bag):
    info = yaml.safe_load(open(os.path.join(bag, "metadata.yaml")))["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["duration"]["nanoseconds"] > 0 and info["starting_time"]["nanoseconds_since_epoch"] > 0
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert topics["/slip/apex_state"]["message_count"] == 12
    assert info["message_count"] == sum(t["message_count"] for t in topics.values())
    # the QoS the publishers offer, read from the graph as rosbag2 does (DDS does not carry the history
    # kind, so the graph says "unknown" for it, as in bags that ros2 bag record writes)
    qos = topics["/slip/apex_state"]["topic_metadata"]["offered_qos_profiles"][0]
    assert qos["reliability"] == "reliable" and qos["durability"] == "volatile"
    rosout = topics["/rosout"]["topic_metadata"]["offered_qos_profiles"]
    assert rosout and all(q["durability"] == "transient_local" for q in rosout)  # every node's /rosout publisher
    for t in topics.values():  # the live graph's type hashes
        assert t["topic_metadata"]["type_description_hash"].startswith("RIHS01_"), t
    assert info["relative_file_paths"] == [os.path.basename(bag) + "_0.mcap"]


def test_mcap_file_layout(bag):
    from mcap.reader import make_reader

    with open(os.path.join(bag, os.path.basename(bag) + "_0.mcap"), "rb") as fh:
        r = make_reader(fh)
        header = r.get_header()
        summary = r.get_summary()
        meta = {m.name: m for m in r.iter_metadata()}
    assert header.profile == "ros2"
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    assert all("offered_qos_profiles" in c.metadata for c in summary.channels.values())
    assert all(c.metadata["topic_type_hash"].startswith("RIHS01_") for c in summary.channels.values())
    assert {c.topic for c in summary.channels.values()} == {"/slip/apex_state", "/slip/touchdown_command",
                                                            "/slip/step_outcome", "/diagnostics", "/rosout"}
    apex_schema = next(s for s in summary.schemas.values() if s.name == "slip_msgs/msg/ApexState")
    assert b"MSG: std_msgs/Header" in apex_schema.data and b"MSG: builtin_interfaces/Time" in apex_schema.data
    assert summary.statistics.message_count > 36
    assert {"rosbag2", "slip_run", "slip_models"} <= set(meta)
    assert json.loads(meta["slip_run"].metadata["parameters"])["controller"] == "nlqr-p2"


def test_kill_9_recorder_keeps_everything_but_the_last_flush(tmp_path):
    launch, p = start_stack(tmp_path, steps=200, sim_params={"real_time_factor": 10.0})
    try:
        for proc in launch.procs:  # the launcher's session (one scheduling group), a process group each (kill_at)
            assert os.getsid(proc.popen.pid) == os.getsid(0), proc.name
            assert os.getpgid(proc.popen.pid) == proc.popen.pid, proc.name
        at_kill = kill_at(launch, p["progress"], "recorder", 25)
    finally:
        launch.stop()
    c = read_bag(p["bag"])
    steps = sorted(o.step for o in c.messages["/slip/step_outcome"])
    assert steps == list(range(len(steps)))  # a contiguous prefix of the run
    # flush period 0.5 s at real_time_factor 10 (~15 steps/s): at most ~8 steps, allow 12
    assert len(steps) >= at_kill - 12
    assert os.path.isfile(os.path.join(p["bag"], "metadata.yaml"))  # refreshed at every flush


def _chunks(mcap_file: Path) -> list[tuple[int, int, Counter]]:
    """Return (first byte, end byte, messages per topic) of each chunk, from the file's own chunk and message index."""
    import io

    from mcap.reader import StreamReader, make_reader
    from mcap.records import MessageIndex

    data = mcap_file.read_bytes()
    with open(mcap_file, "rb") as fh:
        summary = make_reader(fh).get_summary()
    rows = []
    for ci in sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset):
        counts = Counter()
        for channel, at in ci.message_index_offsets.items():
            index = next(r for r in StreamReader(io.BytesIO(data[at:]), skip_magic=True).records
                         if isinstance(r, MessageIndex))
            counts[summary.channels[channel].topic] += len(index.records)
        rows.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, counts))
    return rows


def test_truncated_bag_is_read_up_to_the_last_chunk(bag, tmp_path):
    f = Path(bag) / (os.path.basename(bag) + "_0.mcap")
    chunks = _chunks(f)
    # the recorder batches, so which chunk the steps land in varies by run: cut where they are
    k = max(i for i, (_, _, n) in enumerate(chunks) if n["/slip/step_outcome"])
    start, end, _ = chunks[k]
    for cut, whole in (((start + end) // 2, chunks[:k]), (end, chunks[: k + 1])):  # inside chunk k; just after it
        d = tmp_path / f"cut{cut}"
        shutil.copytree(bag, d)
        (d / f.name).write_bytes(f.read_bytes()[:cut])
        c = read_bag(str(d))
        assert c.truncated and any("ends early" in p for p in c.problems)
        assert {t: len(m) for t, m in c.messages.items()} == +sum((n for _, _, n in whole), Counter())
        assert analyze(c)["steps"] == sum(n["/slip/step_outcome"] for _, _, n in whole)
    assert analyze(c)["steps"] > 0
    r = subprocess.run([sys.executable, "-m", "slip_core", "bag", "analyze", str(d)], capture_output=True,
                       text=True)
    assert r.returncode == 0 and "ends early" in r.stdout


def test_bag_without_metadata_yaml_still_reads(bag, tmp_path):
    d = tmp_path / "nometa"
    shutil.copytree(bag, d)
    os.remove(d / "metadata.yaml")
    c = read_bag(str(d))
    assert c.count("/slip/step_outcome") == 12 and any("metadata.yaml" in p for p in c.problems)


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all"])
def test_empty_or_non_mcap_file_is_a_one_line_error(tmp_path, content):
    f = tmp_path / "x.mcap"
    f.write_bytes(content)
    with pytest.raises(BagError, match="not an MCAP file"):
        read_bag(str(f))
    r = subprocess.run([sys.executable, "-m", "slip_core", "bag", "info", str(f)], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr


def test_bags_are_never_overwritten(tmp_path):
    (tmp_path / "run").mkdir()
    assert unique_bag_dir(str(tmp_path), "run") == str(tmp_path / "run-1")
    with pytest.raises(BagError, match="never overwritten"):
        BagWriter(str(tmp_path / "run"))


def test_info_and_analyze_cli(bag):
    r = subprocess.run([sys.executable, "-m", "slip_core", "bag", "info", bag, "--json"], capture_output=True,
                       text=True)
    d = json.loads(r.stdout)
    assert d["topics"]["/slip/apex_state"]["count"] == 12 and d["run_parameters"]["steps"] == 12
    r = subprocess.run([sys.executable, "-m", "slip_core", "bag", "analyze", bag, bag, "--json"], capture_output=True,
                       text=True)
    d = json.loads(r.stdout)
    assert len(d["runs"]) == 2 and d["runs"][0]["steps"] == 12 and d["runs"][0]["deadline_misses"] == 0


def test_analyze_writes_plots(bag, tmp_path):
    r = subprocess.run([sys.executable, "-m", "slip_core", "bag", "analyze", bag, "--plot", str(tmp_path)],
                       capture_output=True, text=True)
    assert r.returncode == 0
    assert (tmp_path / "run_report.png").stat().st_size > 10_000
    assert (tmp_path / "latency_breakdown.png").stat().st_size > 10_000


def test_every_step_carries_its_latency_breakdown_on_one_clock(bag):
    """The stamps are ordered along the path and the stages add up to apex -> command received."""
    from slip_core.runtime.latency import STAGES

    c = read_bag(bag)
    report = analyze(c)
    bd = report["latency_breakdown"]
    assert bd["steps"] == list(range(12))
    s = bd["series_ms"]
    for k in range(12):
        path = [s[st][k] for st in STAGES if st != "apply"]
        assert all(v >= -1e-3 for v in path), path  # ordered stamps (1 us of rounding)
        assert sum(path) == pytest.approx(s["apex_to_command"][k], abs=1e-3)
    assert bd["summary_ms"]["solve"]["n"] == 12 and bd["summary_ms"]["solve"]["p50"] > 0


def test_rerun_controller_matches_recorded_commands(bag):
    r = subprocess.run([sys.executable, "-m", "slip_core", "bag", "replay", bag, "--rerun-controller", "nlqr-p2",
                        "--json"], capture_output=True, text=True)
    d = json.loads(r.stdout)
    assert d["compared"] == 12 and d["max_abs_d_touchdown_angle"] < 1e-6


def test_replay_republishes_over_ros(bag):
    lis = subprocess.Popen([sys.executable, os.path.join(HELPERS, "count_listener.py"), "8"], stdout=subprocess.PIPE,
                           text=True)
    assert lis.stdout.readline().strip() == "ready"
    r = subprocess.run([sys.executable, "-m", "slip_core", "bag", "replay", bag, "--rate", "0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    out = json.loads(lis.communicate(timeout=30)[0].strip().splitlines()[-1])
    assert out["steps"] == list(range(12))


def test_a_batch_recorder_stopped_by_sigint_keeps_what_dds_had_queued(tmp_path):
    """drain_period > 0 takes messages in batches; a stop takes one more, so nothing that had come is lost."""
    import signal
    import time

    from slip_core.io.launcher import Launch

    launch = Launch(str(tmp_path / "run"))
    bags = {"batch": str(tmp_path / "batch"), "each": str(tmp_path / "each")}
    batch = launch.start("rec-batch", "slip_bringup", "slip_recorder",
                         {"bag_dir": bags["batch"], "topics": ["/chatter_a"], "drain_period": 1.0})
    launch.start("rec-each", "slip_bringup", "slip_recorder",
                 {"bag_dir": bags["each"], "topics": ["/chatter_a"], "drain_period": 0.0})
    talker = subprocess.Popen([sys.executable, f"{HELPERS}/talker.py", "4", "/chatter_a", "--subscribers=2"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert talker.stdout.readline().strip() == "publishing"
        time.sleep(2.5)  # mid-stretch, up to a second after the batch recorder's last batch
        stopped = time.time_ns()
        batch.popen.send_signal(signal.SIGINT)
        assert batch.popen.wait(timeout=10) == 0
        assert talker.wait(timeout=60) == 0
    finally:
        talker.kill()
        launch.stop()
    got = {k: read_bag(v) for k, v in bags.items()}
    each = [m.data for m, t in zip(got["each"].messages["/chatter_a"], got["each"].log_times["/chatter_a"])
            if t < stopped - 20_000_000]  # what had come 20 ms before the stop (the two recorders' stamps differ)
    kept = [m.data for m in got["batch"].messages["/chatter_a"]]
    assert len(each) > 30 and kept[:len(each)] == each == [str(k) for k in range(len(each))]
    with open(batch.log, encoding="utf-8") as fh:
        summary = json.loads(fh.read().strip().splitlines()[-1])
    assert 0 < summary["batches"] < len(kept)  # it woke per batch, not per message


def test_the_recorder_takes_topics_by_list_or_records_them_all(tmp_path):
    from slip_core.io.launcher import Launch

    launch = Launch(str(tmp_path / "run"))
    bags = {"list": str(tmp_path / "list"), "all": str(tmp_path / "all"), "regex": str(tmp_path / "regex")}
    launch.start("rec-list", "slip_bringup", "slip_recorder", {"bag_dir": bags["list"], "topics": ["/chatter_a"]})
    launch.start("rec-all", "slip_bringup", "slip_recorder", {"bag_dir": bags["all"]})
    launch.start("rec-regex", "slip_bringup", "slip_recorder", {"bag_dir": bags["regex"], "topic_regex": "_b$"})
    try:
        # each topic has two recorders (the list or the regex one, and the record-everything one)
        subprocess.run([sys.executable, f"{HELPERS}/talker.py", "4", "/chatter_a", "/chatter_b", "--subscribers=2"],
                       timeout=120, check=True)
    finally:
        launch.stop()
    got = {k: read_bag(v) for k, v in bags.items()}
    assert set(got["list"].messages) == {"/chatter_a"} and got["list"].count("/chatter_a") > 20
    assert set(got["regex"].messages) == {"/chatter_b"}
    assert {"/chatter_a", "/chatter_b", "/rosout"} <= set(got["all"].messages)  # ros2 bag record -a
    assert got["all"].messages["/chatter_a"][-1].data.isdigit()
