"""Every file a user hands the stack is checked once, at the edge; damaged bags are recovered and say so.

Real files throughout: bags written by the stack's own BagWriter with real CDR messages, the committed
models directory with its manifest, and the CLI run in-process through its entry point.  The
property-based tests (hypothesis) generate the damage; each asserts the contract: a one-line
refusal, or the correct partial result, and never a traceback.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from slip_core.artifacts.laws import load_branch_table_3d, load_law, load_law_3d
from slip_core.artifacts.manifest import ModelFileError, read_manifest
from slip_core.artifacts.registry import verify_models
from slip_core.artifacts.schemas import MAX_DEPTH, DocumentError, json_depth, yaml_depth
from slip_core.artifacts.surrogate import load_model
from slip_core.cli.main import main as slip_main
from slip_core.io.bags import BagError, BagWriter, read_bag

N_MESSAGES, PER_CHUNK = 60, 4
TOPIC = "/slip/step_outcome"
#: Examples per property: 40 in the suite, more under `make fuzz` (CI runs it with 400). Derandomized, so a
#: CI run is reproducible; SLIP_FUZZ_RANDOM=1 explores new examples (a failure prints its reproduction).
FUZZ = settings(max_examples=int(os.environ.get("SLIP_FUZZ_EXAMPLES", "40")), deadline=None,
                derandomize=os.environ.get("SLIP_FUZZ_RANDOM") != "1", database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


# ------------------------------------------------------------------------------ fixtures
def _write_bag(path: str, close: bool) -> str:
    from rclpy.serialization import serialize_message

    from slip_msgs.msg import StepOutcome

    w = BagWriter(path, {"slip_run": {"run_id": "fuzz", "parameters": json.dumps({"controller": "dlqr"})}})
    w.add_topic(TOPIC, "slip_msgs/msg/StepOutcome")
    for i in range(N_MESSAGES):
        w.write(TOPIC, serialize_message(StepOutcome(step=i, next_vx=0.1 * i, next_z=1.0 + 0.001 * i)),
                log_time=1_000_000_000 + i * 1_000_000)
        if i % PER_CHUNK == PER_CHUNK - 1:
            w.flush()
    if close:
        w.close()
    return path


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("bags")
    return {"closed": _write_bag(str(d / "closed"), True), "killed": _write_bag(str(d / "killed"), False)}


def _mcap(bag: str) -> str:
    return os.path.join(bag, os.path.basename(bag) + "_0.mcap")


def _chunks(bag: str) -> list[tuple[int, int]]:
    """Return (offset, record length) of every chunk, walking the record framing of the intact file."""
    data, pos, out = open(_mcap(bag), "rb").read(), 8, []
    while pos + 9 <= len(data):
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        if op == 0x06:
            out.append((pos, 9 + length))
        if op in (0x0F, 0x02):  # data end, footer
            break
        pos += 9 + length
    return out


def _damaged_copy(bag: str, dest, mutate) -> str:
    out = str(dest / os.path.basename(bag))
    if os.path.exists(out):
        shutil.rmtree(out)
    shutil.copytree(bag, out)
    data = bytearray(open(_mcap(out), "rb").read())
    mutate(data)
    with open(_mcap(out), "wb") as fh:
        fh.write(bytes(data))
    return out


def _steps(contents) -> list[int]:
    return [m.step for m in contents.messages.get(TOPIC, [])]


def _cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = slip_main(list(argv))
        except SystemExit as e:
            rc = e.code
    return rc, out.getvalue(), err.getvalue()


# ------------------------------------------------------------------------------ bags: damage by design
@pytest.mark.parametrize("kind", ["closed", "killed"])
def test_a_damaged_chunk_is_skipped_and_counted_and_reading_resumes(bags, tmp_path, kind):
    offset, length = _chunks(bags[kind])[5]
    lost = list(range(5 * PER_CHUNK, 6 * PER_CHUNK))

    def mutate(b):
        mid = offset + length // 2
        b[mid:mid + 6] = b"\xa5" * 6

    c = read_bag(_damaged_copy(bags[kind], tmp_path, mutate))
    assert _steps(c) == [i for i in range(N_MESSAGES) if i not in lost]
    damaged = [p for p in c.problems if p.startswith("damaged: damaged chunk")]
    assert len(damaged) == 1 and f"at byte {offset}" in damaged[0]
    assert f"; {PER_CHUNK} messages lost" in damaged[0]  # counted from the message index after the chunk
    assert c.truncated == (kind == "killed")  # the killed recorder's file has no summary, as after kill -9


def test_a_damaged_chunk_length_resynchronises_on_the_next_record(bags, tmp_path):
    def mutator(kind):
        offset = _chunks(bags[kind])[3][0]

        def mutate(b):  # the chunk's length field: the record no longer frames
            b[offset + 1:offset + 9] = b"\xff" * 8
        return mutate

    for kind in ("closed", "killed"):
        c = read_bag(_damaged_copy(bags[kind], tmp_path, mutator(kind)))
        assert _steps(c) == [i for i in range(N_MESSAGES) if not 3 * PER_CHUNK <= i < 4 * PER_CHUNK], kind
        assert any("damaged chunk" in p for p in c.problems)
    closed = read_bag(_damaged_copy(bags["closed"], tmp_path, mutator("closed")))
    assert any(f"read {N_MESSAGES - PER_CHUNK} of the {N_MESSAGES} messages" in p for p in closed.problems)


def test_damaged_leading_metadata_records_lose_only_themselves(bags, tmp_path):
    def mutate(b):  # the first record after the header: the slip_run metadata
        hdr_len = struct.unpack_from("<Q", b, 9)[0]
        first = 8 + 9 + hdr_len
        b[first:first + 12] = b"\x00" * 12

    for kind in ("closed", "killed"):
        c = read_bag(_damaged_copy(bags[kind], tmp_path, mutate))
        assert _steps(c) == list(range(N_MESSAGES)), kind
        assert "slip_run" not in c.metadata
        assert any(p.startswith("damaged:") for p in c.problems)
    c = read_bag(_damaged_copy(bags["closed"], tmp_path, mutate))
    assert any("metadata records lost: slip_run" in p for p in c.problems)  # named from the summary's index


@pytest.mark.parametrize("text", [b"\xff\xfe not utf-8 \x80", b"rosbag2_bagfile_information: [1, 2]\n",
                                  b"rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: mcap\n"
                                  b"  relative_file_paths: not-a-list\n",
                                  b"rosbag2_bagfile_information:\n  relative_file_paths: ['../../etc/passwd']\n",
                                  b"a: &x [1]\nb: *x\n", b"[" * 5000 + b"]" * 5000])
def test_a_broken_metadata_yaml_is_reported_and_the_mcap_read_on_its_own(bags, tmp_path, text):
    d = _damaged_copy(bags["closed"], tmp_path, lambda b: None)
    with open(os.path.join(d, "metadata.yaml"), "wb") as fh:
        fh.write(text)
    c = read_bag(d)
    assert _steps(c) == list(range(N_MESSAGES))
    notes = [p for p in c.problems if "metadata.yaml" in p]
    assert len(notes) == 1 and notes[0].startswith("damaged: ") and "\n" not in notes[0]
    rc, out, err = _cli("bag", "info", d)
    assert rc == 0 and "damaged: " in out and "Traceback" not in err


# ------------------------------------------------------------------------------ bags: damage by hypothesis
@pytest.mark.fuzz
@FUZZ
@given(kind=st.sampled_from(["closed", "killed"]), data=st.data())
def test_any_overwrite_or_truncation_gives_a_clean_partial_result(bags, tmp_path, kind, data):
    size = os.path.getsize(_mcap(bags[kind]))
    if data.draw(st.booleans(), label="truncate"):
        cut = data.draw(st.integers(0, size - 1), label="cut")

        def mutate(b):
            del b[cut:]
    else:
        at = data.draw(st.integers(0, size - 1), label="offset")
        junk = data.draw(st.binary(min_size=1, max_size=24), label="bytes")

        def mutate(b):
            b[at:at + len(junk)] = junk[:max(0, len(b) - at)]

    d = _damaged_copy(bags[kind], tmp_path, mutate)
    try:
        c = read_bag(d)
    except BagError as e:
        assert "\n" not in str(e)
    else:
        steps = _steps(c)
        assert steps == sorted(set(steps)) and set(steps) <= set(range(N_MESSAGES))
        for m in c.messages.get(TOPIC, []):  # what is read is what was written
            assert m.next_vx == pytest.approx(0.1 * m.step) and m.next_z == pytest.approx(1.0 + 0.001 * m.step)
        if len(steps) < N_MESSAGES:
            assert c.problems, "messages went missing without a note"
    rc, out, err = _cli("bag", "info", d)
    assert rc in (0, 2) and "Traceback" not in err
    if rc == 2:
        assert err.count("\n") == 1


def _summary_start(bag: str) -> int | None:
    """Return where the intact file's summary section starts (None for a file without a footer)."""
    data = open(_mcap(bag), "rb").read()
    if data[-8:] != b"\x89MCAP0\r\n":
        return None
    return struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]


@pytest.mark.fuzz
@FUZZ
@given(kind=st.sampled_from(["closed", "killed"]), data=st.data())
def test_every_chunk_no_damage_touches_is_read_and_every_damage_is_said(bags, tmp_path, kind, data):
    """Overwrites (4 to 256 bytes, one to four of them) and a cut, anywhere: every chunk that no damaged byte
    touches is read, when its channel's definition survives (the first chunk, or an intact summary), each
    message as written; and a changed or cut file always says so."""
    original = open(_mcap(bags[kind]), "rb").read()
    size = len(original)
    writes = data.draw(st.lists(st.tuples(st.integers(0, size - 1), st.binary(min_size=4, max_size=256)),
                                min_size=0, max_size=4), label="overwrites")
    cut = data.draw(st.one_of(st.none(), st.integers(0, size - 1)), label="cut")

    def mutate(b):
        for at, junk in writes:
            b[at:at + len(junk)] = junk[:max(0, len(b) - at)]
        if cut is not None:
            del b[cut:]

    d = _damaged_copy(bags[kind], tmp_path, mutate)
    damaged = bytearray(open(_mcap(d), "rb").read())
    changed = [i for i in range(min(size, len(damaged))) if damaged[i] != original[i]]
    end = len(damaged) if cut is not None else size

    def untouched(lo, hi):
        return hi <= end and not any(lo <= i < hi for i in changed)

    chunks = _chunks(bags[kind])
    summary = _summary_start(bags[kind])
    definitions = untouched(*chunks[0][:1], chunks[0][0] + chunks[0][1]) or (
        summary is not None and untouched(summary, size))
    expected = {k for i, (off, n) in enumerate(chunks) if untouched(off, off + n) and definitions
                for k in range(i * PER_CHUNK, (i + 1) * PER_CHUNK)}
    try:
        c = read_bag(d)
    except BagError as e:  # not an MCAP file any more (its magic was hit): one line, and nothing to read
        assert "\n" not in str(e) and any(i < 8 for i in changed) or len(damaged) < 8
        return
    steps = _steps(c)
    assert expected <= set(steps), sorted(expected - set(steps))
    for m in c.messages.get(TOPIC, []):  # what is read is what was written
        assert m.next_vx == pytest.approx(0.1 * m.step) and m.next_z == pytest.approx(1.0 + 0.001 * m.step)
    if changed or cut is not None:
        assert c.problems, "a changed or cut file read without a note"
    if cut is not None:
        assert c.truncated and any(p.startswith("truncated:") for p in c.problems)


@pytest.mark.parametrize("keep", [8, 9, 100, -12, -30, -1])
def test_a_cut_anywhere_says_truncated_even_inside_the_summary_or_after_the_magic(bags, tmp_path, keep):
    size = os.path.getsize(_mcap(bags["closed"]))
    n = keep if keep > 0 else size + keep
    c = read_bag(_damaged_copy(bags["closed"], tmp_path, lambda b: b.__delitem__(slice(n, None))))
    assert c.truncated and any(p.startswith("truncated: the file ends early") for p in c.problems), c.problems
    rc, out, err = _cli("bag", "info", _damaged_copy(bags["closed"], tmp_path,
                                                     lambda b: b.__delitem__(slice(n, None))), "--json")
    assert rc == 0 and json.loads(out)["truncated"] is True


def test_an_overwrite_outside_every_chunk_is_said_by_the_data_sections_crc(bags, tmp_path):
    def mutate(b):  # a byte of the slip_run metadata record's value: no CRC of its own
        hdr_len = struct.unpack_from("<Q", b, 9)[0]
        first = 8 + 9 + hdr_len
        b[first + 40] ^= 0x01

    c = read_bag(_damaged_copy(bags["closed"], tmp_path, mutate))
    assert _steps(c) == list(range(N_MESSAGES))
    assert any("data section's CRC does not match" in p for p in c.problems), c.problems


# ------------------------------------------------------------------------------ models directories
def _copy_models(models_dir: str, dest) -> str:
    d = dest / "models"
    if not d.exists():
        shutil.copytree(models_dir, d)
    return str(d)


#: Each manifest entry and the loader the controller node uses for it (the factory's calls).
CONTROLLER_LOADERS = {
    "p2": lambda d, e: load_model("p2", d),
    "gp": lambda d, e: load_model("gp", d),
    "nn-kd": lambda d, e: load_model("nn-kd", d),
    "deadbeat-2d": lambda d, e: load_law("deadbeat-2d", d),
    "deadbeat-3d": lambda d, e: load_law_3d(d),
    "deadbeat-3d-branches": lambda d, e: load_branch_table_3d(d),
}


def _json_values():
    scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20),
                        st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=12))
    return st.recursive(scalars, lambda inner: st.lists(inner, max_size=3)
                        | st.dictionaries(st.text(max_size=8), inner, max_size=3), max_leaves=6)


def _paths(doc, prefix=()):
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, prefix + (i,))


@pytest.mark.fuzz
@FUZZ
@given(data=st.data())
def test_slip_models_and_the_controller_refuse_the_same_manifests(models_dir, tmp_path, data):
    d = _copy_models(models_dir, tmp_path)
    with open(os.path.join(models_dir, "manifest.json")) as fh:
        original = json.load(fh)
    doc = json.loads(json.dumps(original))
    relevant = [p for p in _paths(doc) if len(p) < 3 or p[1] in CONTROLLER_LOADERS]
    path = data.draw(st.sampled_from(relevant), label="field")
    value = data.draw(_json_values(), label="value")
    if path:
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        parent[path[-1]] = value
    else:
        doc = value
    with open(os.path.join(d, "manifest.json"), "w") as fh:
        json.dump(doc, fh)

    try:
        rows = {r["name"]: r for r in verify_models(d)}
        refused_by_models = {name: not rows.get(name, {"ok": False})["ok"] for name in CONTROLLER_LOADERS}
    except ModelFileError as e:
        assert "\n" not in str(e)
        refused_by_models = dict.fromkeys(CONTROLLER_LOADERS, True)
    for name, load in CONTROLLER_LOADERS.items():
        try:
            load(d, name)
            refused = False
        except ModelFileError as e:
            assert "\n" not in str(e)
            refused = True
        assert refused == refused_by_models[name], (name, path, value)
    rc, out, err = _cli("models", "--dir", d)
    assert rc in (0, 2) and "Traceback" not in err


@pytest.mark.parametrize("mutation, expected", [
    ({"file": "../outside.npz"}, "inside its directory"),
    ({"file": "/etc/passwd"}, "inside its directory"),
    ({"sha256": 5}, "$.models.p2.sha256"),
    ({"params": "mass=100"}, "$.models.p2.params"),
    ({"sha256": None, "drop": "sha256"}, "'sha256' is a required property"),
])
def test_manifest_entries_are_refused_with_file_field_and_expectation(models_dir, tmp_path, mutation, expected):
    d = _copy_models(models_dir, tmp_path)
    m = json.load(open(os.path.join(models_dir, "manifest.json")))
    entry = m["models"]["p2"]
    if "drop" in mutation:
        del entry[mutation["drop"]]
    else:
        entry.update(mutation)
    json.dump(m, open(os.path.join(d, "manifest.json"), "w"))
    for attempt in (lambda: read_manifest(d), lambda: load_model("p2", d)):
        with pytest.raises(ModelFileError) as e:
            attempt()
        assert "manifest.json" in str(e.value) and expected in str(e.value) and "\n" not in str(e.value)


def test_a_symlink_out_of_the_models_directory_is_refused(models_dir, tmp_path):
    d = _copy_models(models_dir, tmp_path)
    outside = tmp_path / "elsewhere.npz"
    shutil.copy(os.path.join(d, "p2.npz"), outside)
    os.remove(os.path.join(d, "p2.npz"))
    os.symlink(outside, os.path.join(d, "p2.npz"))
    with pytest.raises(ModelFileError, match="outside the models directory"):
        load_model("p2", d)
    assert not {r["name"]: r for r in verify_models(d)}["p2"]["ok"]


def test_deep_or_huge_manifests_are_refused_before_parsing(models_dir, tmp_path):
    d = _copy_models(models_dir, tmp_path)
    deep = '{"format": "slip-models/1", "models": ' + "[" * 100_000 + "]" * 100_000 + "}"
    assert json_depth(deep) == 100_001
    open(os.path.join(d, "manifest.json"), "w").write(deep)
    with pytest.raises(ModelFileError, match=f"nested 100001 deep, more than the limit of {MAX_DEPTH}"):
        read_manifest(d)
    with open(os.path.join(d, "manifest.json"), "w") as fh:
        fh.write('{"format": "slip-models/1", "models": {}, "pad": "' + "x" * (5 << 20) + '"}')
    with pytest.raises(ModelFileError, match="more than the limit"):
        read_manifest(d)


@pytest.mark.fuzz
@FUZZ
@given(header=st.one_of(_json_values(), st.fixed_dictionaries({"format": st.just("slip-surrogate/1"),
                                                               "kind": st.sampled_from(["p2", "gp", "nn", "x"])},
                                                              optional={"params": _json_values(),
                                                                        "domain": _json_values(),
                                                                        "state_names": _json_values()})))
def test_any_model_header_loads_or_is_refused_in_one_line(models_dir, tmp_path, header):
    from slip_core.artifacts.files import file_sha256

    d = _copy_models(models_dir, tmp_path)
    with np.load(os.path.join(models_dir, "p2.npz")) as z:
        arrays = {k: z[k] for k in z.files if k != "header"}
    path = os.path.join(d, "p2.npz")
    with open(path, "wb") as fh:
        np.savez(fh, header=np.array(json.dumps(header)), **arrays)
    m = json.load(open(os.path.join(models_dir, "manifest.json")))
    m["models"]["p2"]["sha256"] = file_sha256(path)
    json.dump(m, open(os.path.join(d, "manifest.json"), "w"))
    with pytest.raises(ModelFileError) as e:  # no generated header is the original's
        load_model("p2", d)
    assert "p2.npz" in str(e.value) and "\n" not in str(e.value)


def test_a_model_npz_that_inflates_past_the_limit_is_refused_before_loading(models_dir, tmp_path):
    import zipfile

    from slip_core.artifacts.files import file_sha256

    d = _copy_models(models_dir, tmp_path)
    path = os.path.join(d, "p2.npz")
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("header.npy", b"\x00" * (300 << 20))  # 300 MB of zeros, ~300 kB on disk
    m = json.load(open(os.path.join(models_dir, "manifest.json")))
    m["models"]["p2"]["sha256"] = file_sha256(path)
    json.dump(m, open(os.path.join(d, "manifest.json"), "w"))
    with pytest.raises(ModelFileError, match="uncompressed, more than the limit"):
        load_model("p2", d)


def test_yaml_depth_and_aliases_are_checked_from_tokens():
    assert yaml_depth("a:\n  b:\n    c: [1, {d: 2}]\n") == 5
    with pytest.raises(DocumentError, match="anchors and aliases"):
        yaml_depth("a: &x 1\nb: *x\n")


# ------------------------------------------------------------------------------ CLI arguments
_ARG_TEXT = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers().map(str),
                      st.text(alphabet="0123456789.-+eEinfa x", max_size=8))


@pytest.mark.fuzz
@FUZZ
@given(vx=_ARG_TEXT, z=_ARG_TEXT, angle=_ARG_TEXT, vy=_ARG_TEXT)
def test_slip_step_answers_any_argument_with_a_result_or_one_line(vx, z, angle, vy):
    rc, out, err = _cli("step", f"--vx={vx}", f"--z={z}", f"--touchdown-angle={angle}", f"--vy={vy}", "--json")
    assert rc in (0, 2) and "Traceback" not in err
    if rc == 2:
        assert err.count("\n") == 1
    else:  # accepted: every input was a finite number inside the stated bounds
        d = json.loads(out)["input"]
        assert all(np.isfinite([d["vx"], d["z"], d["vy"], d["touchdown_angle"]]))
        assert 0 < d["z"] <= 50 and abs(d["vx"]) <= 50 and abs(d["vy"]) <= 50


@pytest.mark.fuzz
@FUZZ
@given(steps=_ARG_TEXT, vx=_ARG_TEXT, z=_ARG_TEXT, rtf=_ARG_TEXT,
       extra=st.lists(st.tuples(st.sampled_from(["min_budget", "fallback", "on_fall", "lockstep", "bogus"]),
                                _ARG_TEXT), max_size=2))
def test_slip_demo_checks_every_option_before_starting_anything(steps, vx, z, rtf, extra):
    argv = ["demo", "--check", f"--steps={steps}", f"--initial-vx={vx}", f"--initial-z={z}",
            f"--real-time-factor={rtf}"]
    for name, value in extra:
        argv += ["--sim-param", f"{name}={value}"]
    rc, out, err = _cli(*argv)  # --check: validate and exit, so an accepted set starts no process
    assert rc in (0, 2) and "Traceback" not in err
    if rc == 2:
        assert err.count("\n") == 1
    else:
        assert 0 <= int(steps) and 0 <= float(vx) <= 20 and 0 < float(z) <= 5 and 0.01 <= float(rtf) <= 100


# ------------------------------------------------------------------------------ message field values
_FIELD = st.floats(allow_nan=True, allow_infinity=True)


@pytest.mark.fuzz
@FUZZ
@given(step=st.integers(-2**63, 2**63 - 1), control=st.tuples(_FIELD, _FIELD, _FIELD, _FIELD),
       controller=st.text(max_size=40))
def test_the_simulator_applies_a_command_only_if_it_is_admissible(step, control, controller):
    from slip_core.runtime.sim_loop import LoopConfig, SimLoop
    from slip_core.runtime.simulation import SimConfig, Simulator

    loop = SimLoop(Simulator(SimConfig()), LoopConfig())
    p = loop.publish_apex(0.0)
    v = loop.on_command(0.001, step, control, controller)
    r = loop.on_deadline(p.deadline)
    b = SimConfig().bounds
    admissible = (step == 0 and all(np.isfinite(control)) and control[1] == 0.0
                  and b.touchdown_angle[0] <= control[0] <= b.touchdown_angle[1]
                  and b.stiffness_compression[0] <= control[2] <= b.stiffness_compression[1]
                  and b.stiffness_decompression[0] <= control[3] <= b.stiffness_decompression[1])
    assert v.accepted == admissible
    assert r.outcome.controller == (controller if admissible else "fallback:lqr")
    assert np.all(np.isfinite(loop.sim.state))


@pytest.mark.fuzz
@FUZZ
@given(state=st.tuples(_FIELD, _FIELD), name=st.sampled_from(["dlqr", "nlqr-p2", "nlqr-nn", "deadbeat"]))
def test_every_controller_answers_any_apex_with_a_finite_command(models_dir, paper, state, name):
    from slip_core.control.factory import make_controller

    ctl = _CONTROLLERS.get(name) or _CONTROLLERS.setdefault(name, make_controller(name, models_dir, paper))
    cmd = ctl.solve(np.array(state), budget=0.05)
    assert np.all(np.isfinite(cmd.control())) and -np.pi / 2 < cmd.control()[0] < np.pi / 2


_CONTROLLERS: dict = {}
