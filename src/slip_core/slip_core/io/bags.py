"""Run bags in the rosbag2 layout with MCAP storage: write, read (also truncated), analyse.

Writer choice (evidence in docs/reproduction.md and tests/test_bags.py): the ``mcap`` library's
Writer, because it has a public ``flush()`` that closes the open chunk.  rosbags' MCAP writer
closes a chunk only when it reaches 1 MiB and exposes no flush, so after ``kill -9`` a run
of small messages (~1 KiB per step) would be lost entirely; mcap-ros2-support's writer
writes no metadata.yaml and no QoS.  This module writes what ``ros2 bag record -s mcap``
writes: ``ros2`` profile, ``ros2msg`` schemas with the full concatenated definitions, ``cdr``
channels with ``offered_qos_profiles`` metadata, the in-file ``rosbag2`` metadata record, the
statistics record and ``metadata.yaml`` (version 9), plus the run's parameters and model
manifest as MCAP metadata records (``slip_run``, ``slip_models``).  No ROS import here: the
recorder node hands over serialized (CDR) messages.
"""

from __future__ import annotations

import json
import mmap
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import yaml

from ..artifacts.schemas import MAX_METADATA_YAML_BYTES, METADATA_YAML_SCHEMA, DocumentError, load_yaml_file
from ..runtime.topics import STACK_ROOT_NAMES, normalize_namespace, split_namespace

#: libyaml's emitter where PyYAML was built with it: the pure-Python one took ~0.17 s per metadata.yaml
#: (the models manifest is in it), and the recorder rewrites that file at every flush.
YAML_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


def dump_yaml(doc: object, stream=None) -> str | None:
    """Return doc as block-style YAML text (or write it to stream and return None), by the fastest safe dumper."""
    return yaml.dump(doc, stream, Dumper=YAML_DUMPER, default_flow_style=False)

PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32",
              "int64", "uint64", "string", "wstring"}
SEPARATOR = "=" * 80


class BagError(ValueError):
    """A bag is missing, not MCAP, or unreadable; the message says which and why."""


# ------------------------------------------------------------------------------ definitions
def find_msg_file(type_name: str) -> str:
    """Return the .msg file of 'pkg/msg/Type' from share/ of the AMENT_PREFIX_PATH prefixes."""
    pkg, _, name = type_name.split("/")
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        path = os.path.join(prefix, "share", pkg, "msg", f"{name}.msg")
        if prefix and os.path.isfile(path):
            return path
    raise BagError(f"message definition {type_name} not found under AMENT_PREFIX_PATH (source ros2_ws/env.sh)")


def _deps(text: str, pkg: str) -> list[str]:
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        t = re.sub(r"\[.*\]$", "", line.split()[0])
        t = re.sub(r"<=\d+$", "", t)
        if t in PRIMITIVES:
            continue
        if t == "Header":
            t = "std_msgs/Header"
        full = t if "/" in t else f"{pkg}/{t}"
        a, b = full.split("/")[0], full.split("/")[-1]
        out.append(f"{a}/msg/{b}")
    return out


def full_definition(type_name: str) -> str:
    """Return the ros2msg schema text: the type's .msg plus every dependency (rosbag2 style)."""
    with open(find_msg_file(type_name), encoding="utf-8") as fh:
        main = fh.read()
    seen: list[str] = []
    todo = _deps(main, type_name.split("/")[0])
    parts = [main.rstrip("\n")]
    while todo:
        t = todo.pop(0)
        if t in seen:
            continue
        seen.append(t)
        with open(find_msg_file(t), encoding="utf-8") as fh:
            text = fh.read()
        parts.append(f"{SEPARATOR}\nMSG: {t.replace('/msg/', '/')}\n{text.rstrip(chr(10))}")
        todo += _deps(text, t.split("/")[0])
    return "\n".join(parts) + "\n"


def qos_profiles(depth: int = 10, reliable: bool = True) -> list[dict]:
    """Return offered QoS profiles in rosbag2's version-9 layout (keep-last, volatile)."""
    inf = {"sec": 9223372036, "nsec": 854775807}
    return [{"history": "keep_last", "depth": depth, "reliability": "reliable" if reliable else "best_effort",
             "durability": "volatile", "deadline": dict(inf), "lifespan": dict(inf), "liveliness": "automatic",
             "liveliness_lease_duration": dict(inf), "avoid_ros_namespace_conventions": False}]


# ------------------------------------------------------------------------------ writing
def unique_bag_dir(bags_dir: str, run_id: str) -> str:
    """Return a bag directory path for run_id that does not exist yet (run_id, run_id-1, ...)."""
    base = os.path.join(bags_dir, run_id)
    path, k = base, 0
    while os.path.exists(path):
        k += 1
        path = f"{base}-{k}"
    return path


@dataclass
class _Topic:
    name: str
    type: str
    channel: int
    qos: list[dict]
    count: int = 0
    type_hash: str = ""


class BagWriter:
    """Writes one rosbag2 MCAP bag; ``flush()`` makes everything so far survive a kill."""

    def __init__(self, bag_dir: str, metadata: dict[str, dict[str, str]] | None = None) -> None:
        from mcap.writer import CompressionType, Writer

        if os.path.exists(bag_dir):
            raise BagError(f"{bag_dir} exists; bags are never overwritten")
        os.makedirs(bag_dir)
        self.dir = bag_dir
        self.name = os.path.basename(os.path.normpath(bag_dir))
        self.file = f"{self.name}_0.mcap"
        self._fh = open(os.path.join(bag_dir, self.file), "wb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._fh, chunk_size=256 * 1024, compression=CompressionType.ZSTD, enable_data_crcs=True)
        self._w.start(profile="ros2", library="slip-stack (mcap-python)")
        self.topics: dict[str, _Topic] = {}
        self.t_min, self.t_max = 2**63 - 1, 0
        self.custom = {k: v for k, v in (metadata or {}).items()}
        for name, data in self.custom.items():
            self._w.add_metadata(name, data)
        self._custom_yaml = {k: dump_yaml(v) for k, v in self.custom.items()} or None  # fixed: dumped once
        self.closed = False

    def add_topic(self, topic: str, type_name: str, qos: list[dict] | None = None,
                  definition: str | None = None, type_hash: str = "") -> None:
        """Register a topic with its type, the QoS its publishers offer and its type hash (RIHS01_...)."""
        qos = qos or qos_profiles()
        schema = self._w.register_schema(type_name, "ros2msg", (definition or full_definition(type_name)).encode())
        meta = {"offered_qos_profiles": dump_yaml(qos)}
        if type_hash:
            meta["topic_type_hash"] = type_hash  # as rosbag2's MCAP storage writes it
        ch = self._w.register_channel(topic, "cdr", schema, meta)
        self.topics[topic] = _Topic(topic, type_name, ch, qos, type_hash=type_hash)

    def write(self, topic: str, data: bytes, log_time: int, publish_time: int | None = None) -> None:
        """Write one serialized message (receive time log_time, ns since epoch)."""
        t = self.topics[topic]
        self._w.add_message(t.channel, log_time, bytes(data), publish_time or log_time, sequence=t.count)
        t.count += 1
        self.t_min = min(self.t_min, log_time)
        self.t_max = max(self.t_max, log_time)

    def info(self) -> dict:
        """Return the rosbag2_bagfile_information document (metadata.yaml, version 9)."""
        count = sum(t.count for t in self.topics.values())
        start = self.t_min if count else 0
        dur = max(0, self.t_max - self.t_min) if count else 0
        return {
            "version": 9, "storage_identifier": "mcap", "relative_file_paths": [self.file],
            "duration": {"nanoseconds": dur}, "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": t.name, "type": t.type, "serialization_format": "cdr",
                                    "offered_qos_profiles": t.qos, "type_description_hash": t.type_hash},
                 "message_count": t.count} for t in self.topics.values()],
            "compression_format": "", "compression_mode": "",
            "files": [{"path": self.file, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": dur}, "message_count": count}],
            "custom_data": self._custom_yaml,
            "ros_distro": "kilted",
        }

    def _write_metadata_yaml(self) -> None:
        tmp = os.path.join(self.dir, "metadata.yaml.tmp")
        with open(tmp, "w", encoding="utf-8") as fh:
            dump_yaml({"rosbag2_bagfile_information": self.info()}, fh)
        os.replace(tmp, os.path.join(self.dir, "metadata.yaml"))

    def flush(self) -> None:
        """Close the open chunk, write it to disk, and refresh metadata.yaml."""
        if self.closed:
            return
        self._w.flush()
        os.fsync(self._fh.fileno())
        self._write_metadata_yaml()

    def close(self) -> None:
        """Write the rosbag2 metadata record, the summary, and the final metadata.yaml."""
        if self.closed:
            return
        self._w.add_metadata("rosbag2", {"serialized_metadata": dump_yaml(self.info())})
        self._w.finish()
        self._fh.close()
        self._write_metadata_yaml()
        self.closed = True


# ------------------------------------------------------------------------------ reading
@dataclass
class BagContents:
    """Decoded messages of a bag, per topic, with receive times (ns) and what went wrong."""

    path: str
    mcap_file: str
    messages: dict[str, list] = field(default_factory=dict)
    log_times: dict[str, list[int]] = field(default_factory=dict)
    types: dict[str, str] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    info_yaml: dict | None = None
    truncated: bool = False
    problems: list[str] = field(default_factory=list)
    #: the namespace of the run read ('' = the root); its stack topics are keyed by their root names
    #: (/hopper1/slip/step_outcome is messages['/slip/step_outcome']), so every reader follows it
    namespace: str = ""
    namespaces: list[str] = field(default_factory=list)

    def count(self, topic: str) -> int:
        """Return the number of messages read on a topic."""
        return len(self.messages.get(topic, []))

    def recorded(self, topic: str) -> str:
        """Return the name a topic was recorded under (its namespace put back on a stack topic's root name)."""
        return f"{self.namespace}{topic}" if self.namespace and topic in STACK_ROOT_NAMES else topic


def _mcap_path(bag: str) -> tuple[str, dict | None, list[str]]:
    problems = []
    if os.path.isdir(bag):
        meta = os.path.join(bag, "metadata.yaml")
        info = None
        if os.path.isfile(meta):
            try:
                doc = load_yaml_file(meta, METADATA_YAML_SCHEMA, MAX_METADATA_YAML_BYTES)
                info = doc["rosbag2_bagfile_information"]
            except DocumentError as e:
                problems.append(f"damaged: {e}; reading the .mcap on its own")
        else:
            problems.append("no metadata.yaml (recording interrupted?); reading the .mcap directly")
        files = sorted(f for f in os.listdir(bag) if f.endswith(".mcap"))
        if info and info.get("relative_file_paths"):
            files = [f for f in info["relative_file_paths"] if os.path.isfile(os.path.join(bag, f))] or files
        if not files:
            raise BagError(f"{bag}: no .mcap file in the bag directory")
        return os.path.join(bag, files[0]), info, problems
    if not os.path.exists(bag):
        raise BagError(f"{bag}: no such bag")
    return bag, None, problems


@contextmanager
def _records(path: str, problems: list[str]) -> Iterator[Iterator]:
    """Yield the intact records of an MCAP file (see io.recovery); damage is appended to problems at exit."""
    from .recovery import RecordError, RecoveringReader

    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            data = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
    except OSError as e:
        raise BagError(f"{path}: unreadable ({e.strerror or e})") from None
    try:
        try:
            reader = RecoveringReader(data)
        except RecordError as e:
            raise BagError(f"{path}: {e}") from None
        yield reader
        problems.extend(reader.problems)
        problems.extend(f"damaged: {d.describe()}" for d in reader.damage)
    finally:
        if isinstance(data, mmap.mmap):
            data.close()


def read_bag(bag: str, topics: list[str] | None = None, namespace: str | None = None) -> BagContents:
    """Return the decoded messages of a bag; damaged chunks are skipped and counted, a cut-off file read to its end.

    ``topics`` names topics as recorded or by root name ('/slip/apex_state' also selects
    /hopper1/slip/apex_state). ``namespace`` chooses the run in a bag of several hoppers (default: the
    bag's only namespace, else the first, with a note); its stack topics are keyed by their root names.
    """
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap_ros2.decoder import DecoderFactory

    path, info, problems = _mcap_path(bag)
    out = BagContents(bag, path, info_yaml=info, problems=problems)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    decoders: dict[int, object] = {}
    factory = DecoderFactory()
    unknown: set[str] = set()
    undecodable = orphans = 0
    with _records(path, out.problems) as reader:
        for rec in reader.records():
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Metadata):
                out.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None:
                    orphans += 1
                    continue
                if topics and ch.topic not in topics and split_namespace(ch.topic)[1] not in topics:
                    continue
                if rec.channel_id not in decoders:
                    sc = schemas.get(ch.schema_id)
                    try:
                        dec = factory.decoder_for(ch.message_encoding, sc) if sc else None
                    except Exception:  # noqa: BLE001 - a schema text that does not parse: the topic is skipped
                        dec = None
                    if dec is None:
                        unknown.add(f"{ch.topic} ({sc.name if sc else 'no schema'})")
                    decoders[rec.channel_id] = dec
                    out.types[ch.topic] = sc.name if sc else ""
                dec = decoders[rec.channel_id]
                if dec is None:
                    continue
                try:
                    msg = dec(rec.data)
                except Exception:  # noqa: BLE001 - a message whose bytes do not decode is counted, not fatal
                    undecodable += 1
                    continue
                out.messages.setdefault(ch.topic, []).append(msg)
                out.log_times.setdefault(ch.topic, []).append(rec.log_time)
        cut = reader.truncated_at
        expected = reader.expected_messages()
    for topic, msgs in out.messages.items():  # file order is log order, unless recovery read a chunk late
        times = out.log_times[topic]
        if any(b < a for a, b in zip(times, times[1:])):
            order = sorted(range(len(times)), key=times.__getitem__)
            out.messages[topic], out.log_times[topic] = [msgs[i] for i in order], [times[i] for i in order]
    if cut is not None:
        out.truncated = True
        size = os.path.getsize(path)
        where = (f"the file is {size} bytes, its magic alone" if size <= 8 else
                 f"at byte {cut} of {size}" if cut < size else
                 f"at byte {size}: no footer, so the summary and footer are cut off or were never written")
        out.problems.append(f"truncated: the file ends early ({where}); read every intact chunk before the cut")
    if orphans:
        out.problems.append(f"damaged: {orphans} messages on channels whose definition was lost: skipped")
    if undecodable:
        out.problems.append(f"damaged: {undecodable} messages do not decode: skipped")
    if expected is not None and (reader.damage or undecodable or orphans) and not topics:
        read = sum(len(v) for v in out.messages.values())
        out.problems.append(f"damaged: read {read} of the {expected} messages the summary lists")
    for u in sorted(unknown):
        out.problems.append(f"unknown message type on {u}: skipped")
    _follow_namespace(out, [c.topic for c in channels.values()], namespace)
    if not channels and not out.truncated:
        out.problems.append("the bag holds no channels")
    return out


def _follow_namespace(out: BagContents, channel_topics: list[str], namespace: str | None) -> None:
    """Key the chosen namespace's stack topics by their root names (see BagContents.namespace)."""
    found = sorted({ns for ns, root in map(split_namespace, channel_topics) if root in STACK_ROOT_NAMES})
    if namespace is not None:
        ns = normalize_namespace(namespace)
        if ns not in found:
            raise BagError(f"{out.path}: no stack topics in namespace {ns or '/'} (the bag has: "
                           f"{', '.join(n or '/' for n in found) or 'none'})")
    else:
        ns = found[0] if found else ""
        if len(found) > 1:
            out.problems.append(f"several hoppers in one bag ({', '.join(n or '/' for n in found)}): read {ns or '/'}"
                                " (choose with --namespace)")
    out.namespace, out.namespaces = ns, found
    if not ns:
        return
    for table in (out.messages, out.log_times, out.types):
        for topic in [t for t in table if split_namespace(t)[0] == ns]:
            table[split_namespace(topic)[1]] = table.pop(topic)


def read_raw(bag: str, topics: list[str] | None = None):
    """Yield (topic, type name, log_time ns, serialized bytes) in file order; damage is skipped."""
    from mcap.records import Channel, Message, Schema

    path, _, _ = _mcap_path(bag)
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    with _records(path, []) as reader:
        for rec in reader.records():
            if isinstance(rec, Schema):
                schemas[rec.id] = rec.name
            elif isinstance(rec, Channel):
                channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
            elif isinstance(rec, Message) and rec.channel_id in channels:
                topic, type_name = channels[rec.channel_id]
                if not topics or topic in topics:
                    yield topic, type_name, rec.log_time, rec.data


def run_parameters(contents: BagContents) -> dict:
    """Return the run parameters recorded in the bag's slip_run metadata ({} when absent or unreadable)."""
    try:
        d = json.loads(contents.metadata.get("slip_run", {}).get("parameters", "{}"))
    except json.JSONDecodeError:
        return {}
    return d if isinstance(d, dict) else {}


def bag_info(bag: str, namespace: str | None = None) -> dict:
    """Return topics (type, count), duration, start, run parameters and problems of a bag."""
    c = read_bag(bag, namespace=namespace)
    t0 = min((v[0] for v in c.log_times.values() if v), default=0)
    t1 = max((v[-1] for v in c.log_times.values() if v), default=0)
    run = c.metadata.get("slip_run", {})
    try:
        params = json.loads(run.get("parameters", "{}"))
    except json.JSONDecodeError:
        params = {"unparsed": run.get("parameters")}
    return {"bag": bag, "file": c.mcap_file, "run_id": run.get("run_id"),
            "namespace": c.namespace or "/",
            "topics": {c.recorded(t): {"type": c.types.get(t, ""), "count": c.count(t)} for t in sorted(c.messages)},
            "message_count": sum(c.count(t) for t in c.messages), "duration_s": (t1 - t0) * 1e-9,
            "starting_time_ns": t0, "run_parameters": params, "has_metadata_yaml": c.info_yaml is not None,
            "truncated": c.truncated, "problems": c.problems}
