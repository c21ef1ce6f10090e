"""rosbag2-style MCAP bags: writing (recorder), tolerant streaming reading (info, replay, offline trainer).

No rclpy here (it is imported lazily by the two helpers that need it), so the offline trainer reads bags
without ROS: messages are decoded by `mcap_ros2` from the message definitions stored in the file itself.

A bag is what `ros2 bag record -s mcap` (Jazzy) leaves:

    BAG/metadata.yaml       rosbag2_bagfile_information, version 9, storage_identifier mcap
    BAG/<name>_0.mcap       profile ros2; channels: message_encoding cdr, metadata offered_qos_profiles
                            (+ topic_type_hash); schemas: encoding ros2msg, name pkg/msg/Type, data = the
                            .msg text with every dependency appended after 80 '=' and 'MSG: pkg/msg/Type'

`offered_qos_profiles` is the same YAML in metadata.yaml (a list, version 9) and in the channel metadata
(that list dumped as a YAML string): rosbags returns no messages, silently, for a topic where the two differ.

Crash safety (BagWriter): messages go into MCAP chunks of `chunk_size` bytes (or whatever arrived within
`flush_period` seconds); each finished chunk is written and flushed to the OS at once, so a SIGKILL loses
only the chunk in progress. metadata.yaml is written at open and rewritten (atomically) every
`metadata_period` seconds with the counts of the chunks already on disk; `custom_data.hcrl_complete` says
"false" until close() has written the summary section and the final metadata. Readers here never need
metadata.yaml: a bare or truncated .mcap is read record by record up to the first damage.

API (see each docstring):
    BagWriter(path, ...)                 .add_topic(...), .write(topic, data, log_time, publish_time), .tick(),
                                         .flush(), .close()          (context manager)
    BagReader(paths, topics=, decode=)   iterate -> BagMessage in log-time order over many bags / .mcap files;
                                         tolerant of truncation (BagDamageWarning); .problems after reading
    iter_messages(paths, ...)            the same as a generator
    iter_episodes(paths) -> Episode      decoded messages grouped per episode (offline training); .complete
    inspect_bag(path) -> BagSummary      topics, types, counts, QoS, times, completeness (no decoding)
    bag_report(path) -> dict             inspect_bag + episodes / steps / success (what `hcrl bag info` prints)
    repair_bag(path)                     rewrite a damaged bag's readable prefix as a complete bag
    message_definition(type_name)        ros2msg schema text with dependencies
    qos_to_dict / qos_profile_from_dict  rosbag2 v9 QoS dicts <-> rclpy QoSProfile
    dump_qos_profiles / parse_qos_profiles
    header_stamp_ns(data)                header stamp of a CDR message whose first field is std_msgs/Header
"""
from __future__ import annotations

import argparse
import heapq
import json
import logging
import os
import re
import sys
import time
import warnings
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import yaml

log = logging.getLogger("hcrl_ros.bag")

METADATA_FILE = "metadata.yaml"
ROSBAG2_VERSION = 9  # Jazzy's metadata version
ROS_DISTRO = "jazzy"
STORAGE_ID = "mcap"
PROFILE = "ros2"
MESSAGE_ENCODING = "cdr"
SCHEMA_ENCODING = "ros2msg"
LIBRARY = "hcrl_ros bag writer"
DEFAULT_CHUNK_SIZE = 256 * 1024  # bytes of (uncompressed) messages per chunk: what a SIGKILL can lose at most
DEFAULT_FLUSH_PERIOD = 1.0  # seconds: a chunk in progress is closed and flushed at least this often
DEFAULT_METADATA_PERIOD = 2.0  # seconds between metadata.yaml rewrites while recording
# rmw's RMW_DURATION_INFINITE as rosbag2 writes it ({sec: INT64_MAX // 1e9, nsec: INT64_MAX % 1e9}).
INFINITE_DURATION = {"sec": 9223372036, "nsec": 854775807}
_INFINITE_NS = 2**63 - 1
DEFINITION_SEPARATOR = "=" * 80 + "\n"
_CUSTOM_COMPLETE = "hcrl_complete"
_CUSTOM_NAMESPACE = "hcrl_namespace"

_PRIMITIVES = {
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32",
    "int64", "uint64", "string", "wstring",
}


class BagDamageWarning(UserWarning):
    """A bag file is truncated or damaged: messages were read up to the damage."""


class BagDamageError(RuntimeError):
    """Raised instead of BagDamageWarning when a reader is asked to (on_damage='raise')."""


# ------------------------------------------------------------------------------------ message definitions
def _share_dirs(extra: Sequence[str | os.PathLike] = ()) -> list[Path]:
    dirs = [Path(p) for p in extra]
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            dirs.append(Path(prefix) / "share")
    dirs.append(Path(sys.prefix) / "share")  # the venv the ROS wheels and hcrl_msgs are installed into
    return dirs


def _msg_file(type_name: str, search: Sequence[str | os.PathLike] = ()) -> Path:
    package, _, name = _split_type(type_name)
    candidates = [d / package / "msg" / f"{name}.msg" for d in _share_dirs(search)]
    if package == "hcrl_msgs":  # the source tree, for a checkout whose interface package is not built yet
        candidates.append(Path(__file__).resolve().parents[2] / "msg_schemas" / "msg" / f"{name}.msg")
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError(f"no .msg file for {type_name} in {[str(c.parent) for c in candidates]}")


def _split_type(type_name: str) -> tuple[str, str, str]:
    """'pkg/msg/Type' or 'pkg/Type' -> ('pkg', 'msg', 'Type')."""
    parts = type_name.split("/")
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    raise ValueError(f"not a ROS message type name: {type_name!r}")


def _field_types(msg_text: str) -> list[str]:
    """Field type tokens of a .msg text, in order (constants and comments left out)."""
    types = []
    for line in msg_text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split(None, 1)
        if len(parts) < 2:
            continue
        if "=" in parts[1].split(None, 1)[0] or re.match(r"^\w+\s*=", parts[1]):
            continue  # constant: TYPE NAME=VALUE
        types.append(parts[0])
    return types


def _base_type(token: str, package: str) -> str | None:
    """'std_msgs/Header' -> 'std_msgs/msg/Header'; 'float32[]' / 'string<=5' -> None; 'Foo' -> pkg/msg/Foo."""
    base = re.sub(r"\[.*\]$", "", token)
    base = re.sub(r"<=\d+$", "", base)
    if base in _PRIMITIVES:
        return None
    if base == "Header":  # ROS 1 shorthand, still accepted by rosidl
        return "std_msgs/msg/Header"
    if "/" in base:
        pkg, _, name = _split_type(base)
        return f"{pkg}/msg/{name}"
    return f"{package}/msg/{base}"


def message_definition(type_name: str, search: Sequence[str | os.PathLike] = ()) -> str:
    """The full ros2msg text of `type_name` ('pkg/msg/Type'), as rosbag2 stores it in an MCAP schema: the
    .msg text, then for every dependency (depth first, each once) a line of 80 '=', a line
    'MSG: pkg/msg/Type' and that type's .msg text. The .msg files are looked up under AMENT_PREFIX_PATH,
    the venv's share/ and (for hcrl_msgs) the repository's msg_schemas/."""
    seen: set[str] = set()

    def text_of(name: str, depth: int) -> str:
        if depth > 32:
            raise RecursionError(f"message definition of {type_name} nests too deeply")
        package, _, _ = _split_type(name)
        text = _msg_file(name, search).read_text()
        result = text
        for token in _field_types(text):
            dep = _base_type(token, package)
            if dep is None or dep in seen:
                continue
            seen.add(dep)
            if not result.endswith("\n"):
                result += "\n"
            result += "\n" + DEFINITION_SEPARATOR + f"MSG: {dep}\n" + text_of(dep, depth + 1)
        return result

    package, _, name = _split_type(type_name)
    return text_of(f"{package}/msg/{name}", 0)


def starts_with_header(definition: str) -> bool:
    """True when the first field of a (full) message definition is a std_msgs/Header."""
    root = definition.split(DEFINITION_SEPARATOR, 1)[0]
    types = _field_types(root)
    return bool(types) and types[0] in ("std_msgs/Header", "std_msgs/msg/Header", "Header")


def header_stamp_ns(data: bytes | memoryview) -> int | None:
    """Stamp (ns) of a CDR-serialized message whose first field is std_msgs/Header: sec (int32) and nanosec
    (uint32) right after the 4-byte encapsulation header. None when unset (0) or unreadable."""
    if len(data) < 12:
        return None
    order = "little" if data[1] & 1 else "big"
    sec = int.from_bytes(data[4:8], order, signed=True)
    nsec = int.from_bytes(data[8:12], "little" if order == "little" else "big")
    if sec < 0 or nsec >= 1_000_000_000 or (sec == 0 and nsec == 0):
        return None
    return sec * 1_000_000_000 + nsec


# ---------------------------------------------------------------------------------------------------- QoS
def _duration_dict(value) -> dict:
    """rclpy Duration / nanoseconds / {'sec','nsec'} -> {'sec', 'nsec'}; infinite as rosbag2 writes it."""
    if isinstance(value, dict):
        return {"sec": int(value["sec"]), "nsec": int(value["nsec"])}
    ns = value.nanoseconds if hasattr(value, "nanoseconds") else int(value)
    if ns >= _INFINITE_NS or ns < 0:
        return dict(INFINITE_DURATION)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _policy_name(value) -> str:
    name = getattr(value, "name", None)
    if name is None:
        return str(value).lower()
    return name.lower()


def qos_to_dict(profile) -> dict:
    """An rclpy QoSProfile (e.g. TopicEndpointInfo.qos_profile) as a rosbag2 version-9 QoS dict: policies by
    name (history 'keep_last'/'keep_all'/'unknown', reliability, durability, liveliness), durations as
    {sec, nsec}. Discovery reports a publisher's history as unknown with depth 0, and rosbag2 records that."""
    return {
        "history": _policy_name(profile.history),
        "depth": int(profile.depth),
        "reliability": _policy_name(profile.reliability),
        "durability": _policy_name(profile.durability),
        "deadline": _duration_dict(profile.deadline),
        "lifespan": _duration_dict(profile.lifespan),
        "liveliness": _policy_name(profile.liveliness),
        "liveliness_lease_duration": _duration_dict(profile.liveliness_lease_duration),
        "avoid_ros_namespace_conventions": bool(profile.avoid_ros_namespace_conventions),
    }


def dump_qos_profiles(profiles: Sequence[dict]) -> str:
    """The YAML text stored as a channel's `offered_qos_profiles` metadata (same content as metadata.yaml)."""
    if not profiles:
        return ""
    return yaml.safe_dump(list(profiles), sort_keys=False, default_flow_style=False).strip()


_V8_HISTORY = {0: "system_default", 1: "keep_last", 2: "keep_all", 3: "unknown"}
_V8_RELIABILITY = {0: "system_default", 1: "reliable", 2: "best_effort", 3: "unknown", 4: "best_available"}
_V8_DURABILITY = {0: "system_default", 1: "transient_local", 2: "volatile", 3: "unknown", 4: "best_available"}
_V8_LIVELINESS = {0: "system_default", 1: "automatic", 2: "manual_by_node", 3: "manual_by_topic",
                  4: "unknown", 5: "best_available"}


def parse_qos_profiles(value) -> list[dict]:
    """offered_qos_profiles from metadata.yaml (a list, v9) or a channel (a YAML string; v8 numeric policies
    also accepted) -> list of v9 dicts with policy names."""
    if not value:
        return []
    items = yaml.safe_load(value) if isinstance(value, str) else value
    result = []
    for item in items or []:
        d = dict(item)
        for key, table in (("history", _V8_HISTORY), ("reliability", _V8_RELIABILITY),
                           ("durability", _V8_DURABILITY), ("liveliness", _V8_LIVELINESS)):
            v = d.get(key, "unknown")
            d[key] = table.get(v, "unknown") if isinstance(v, int) else str(v).lower()
        d["depth"] = int(d.get("depth", 0))
        for key in ("deadline", "lifespan", "liveliness_lease_duration"):
            d[key] = _duration_dict(d.get(key, INFINITE_DURATION))
        d["avoid_ros_namespace_conventions"] = bool(d.get("avoid_ros_namespace_conventions", False))
        result.append(d)
    return result


def qos_profile_from_dict(d: dict, default_depth: int = 10):
    """A v9 QoS dict -> rclpy QoSProfile for a publisher that offers what was recorded (imports rclpy).
    A recorded 'unknown' history (what discovery reports) becomes keep_last(default_depth), as rosbag2's
    playback does; infinite durations stay the rmw default."""
    from rclpy.duration import Duration
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                           ReliabilityPolicy)

    def policy(enum, name, fallback):
        try:
            value = enum[name.upper()]
        except KeyError:
            return fallback
        return fallback if value.name in ("UNKNOWN", "BEST_AVAILABLE") else value

    history = policy(HistoryPolicy, d.get("history", "unknown"), HistoryPolicy.KEEP_LAST)
    depth = int(d.get("depth", 0))
    if history == HistoryPolicy.KEEP_LAST and depth <= 0:
        depth = default_depth
    if history == HistoryPolicy.SYSTEM_DEFAULT:
        history, depth = HistoryPolicy.KEEP_LAST, default_depth
    kwargs = dict(
        history=history,
        depth=depth,
        reliability=policy(ReliabilityPolicy, d.get("reliability", "reliable"), ReliabilityPolicy.RELIABLE),
        durability=policy(DurabilityPolicy, d.get("durability", "volatile"), DurabilityPolicy.VOLATILE),
        liveliness=policy(LivelinessPolicy, d.get("liveliness", "automatic"), LivelinessPolicy.AUTOMATIC),
    )
    for key in ("deadline", "lifespan", "liveliness_lease_duration"):
        dur = _duration_dict(d.get(key, INFINITE_DURATION))
        if dur != INFINITE_DURATION and (dur["sec"] or dur["nsec"]):
            kwargs[key] = Duration(seconds=dur["sec"], nanoseconds=dur["nsec"])
    return QoSProfile(**kwargs)


# ----------------------------------------------------------------------------------------------- metadata
def read_metadata(bag_dir: str | os.PathLike) -> dict | None:
    """The rosbag2_bagfile_information mapping of BAG/metadata.yaml, or None if missing or unreadable."""
    path = Path(bag_dir) / METADATA_FILE
    try:
        data = yaml.safe_load(path.read_text())
        return data["rosbag2_bagfile_information"]
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return None


def _write_yaml_atomic(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=False))
    os.replace(tmp, path)


@dataclass
class TopicInfo:
    """One topic of a bag (a channel of its MCAP files)."""
    name: str
    type: str
    serialization_format: str = MESSAGE_ENCODING
    offered_qos_profiles: list = field(default_factory=list)
    type_description_hash: str = ""
    message_count: int = 0
    definition: str = ""

    def to_metadata(self, message_count: int | None = None) -> dict:
        return {
            "topic_metadata": {
                "name": self.name,
                "type": self.type,
                "serialization_format": self.serialization_format,
                "offered_qos_profiles": list(self.offered_qos_profiles),
                "type_description_hash": self.type_description_hash,
            },
            "message_count": int(self.message_count if message_count is None else message_count),
        }


def build_metadata(files: Sequence[tuple[str, int, int, int]], topics: Sequence[tuple[TopicInfo, int]],
                   custom_data: dict | None = None) -> dict:
    """metadata.yaml contents. files: (relative path, start ns, end ns, message count) per file;
    topics: (TopicInfo, message count)."""
    counts = [f[3] for f in files]
    starts = [f[1] for f in files if f[3]]
    ends = [f[2] for f in files if f[3]]
    start = min(starts) if starts else 0
    end = max(ends) if ends else 0
    info = {
        "version": ROSBAG2_VERSION,
        "storage_identifier": STORAGE_ID,
        "duration": {"nanoseconds": max(0, end - start)},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": int(sum(counts)),
        "topics_with_message_count": [t.to_metadata(n) for t, n in topics],
        "compression_format": "",  # chunk compression is the storage's business, as with rosbag2 + mcap
        "compression_mode": "",
        "relative_file_paths": [f[0] for f in files],
        "files": [
            {"path": f[0], "starting_time": {"nanoseconds_since_epoch": f[1] if f[3] else 0},
             "duration": {"nanoseconds": max(0, f[2] - f[1]) if f[3] else 0}, "message_count": int(f[3])}
            for f in files
        ],
        "custom_data": {str(k): str(v) for k, v in (custom_data or {}).items()} or None,
        "ros_distro": ROS_DISTRO,
    }
    return {"rosbag2_bagfile_information": info}


# ------------------------------------------------------------------------------------------------- writer
class BagWriter:
    """Writes one rosbag2 bag directory (metadata.yaml + <name>_0.mcap), crash-safe (see the module doc).

        with BagWriter("out/bag", custom_data={"hcrl_namespace": "/hcrl"}) as bag:
            bag.add_topic("/hcrl/observation", "hcrl_msgs/msg/Observation", [qos_to_dict(ROUND_QOS)])
            bag.write("/hcrl/observation", cdr_bytes, log_time=time.time_ns())
            bag.tick()            # call now and then: time-based chunk flush and metadata.yaml refresh

    Log times must not decrease (the recorder writes receive times in arrival order); publish_time defaults
    to the header stamp for messages that start with a std_msgs/Header, else to the log time.
    """

    def __init__(self, path: str | os.PathLike, *, name: str | None = None, compression: str = "zstd",
                 chunk_size: int = DEFAULT_CHUNK_SIZE, flush_period: float = DEFAULT_FLUSH_PERIOD,
                 metadata_period: float = DEFAULT_METADATA_PERIOD, custom_data: dict | None = None,
                 overwrite: bool = False, fsync: bool = False):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise FileExistsError(f"{self.path} exists and is not a directory")
        if self.path.is_dir() and any(self.path.iterdir()) and not overwrite:
            raise FileExistsError(f"bag directory {self.path} exists and is not empty")
        self.path.mkdir(parents=True, exist_ok=True)
        self.name = name or self.path.name
        self.file_name = f"{self.name}_0.mcap"
        self.file_path = self.path / self.file_name
        self.chunk_size = int(chunk_size)
        self.flush_period = float(flush_period)
        self.metadata_period = float(metadata_period)
        self.fsync = fsync
        self.custom_data = {_CUSTOM_COMPLETE: "false", **{k: str(v) for k, v in (custom_data or {}).items()}}
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE,
                "": CompressionType.NONE}[compression.lower()]
        self._stream = open(self.file_path, "wb")
        # Chunk boundaries are ours (flush()), so the writer's own size limit is set out of the way.
        self._writer = Writer(self._stream, chunk_size=2**62, compression=comp)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, TopicInfo] = {}
        self._channel_ids: dict[str, int] = {}
        self._has_header: dict[str, bool] = {}
        self._sequence: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.message_count = 0
        self.start_time: int | None = None
        self.end_time: int | None = None
        self._flushed = ({}, 0, None, None)  # (counts, message_count, start, end) of the chunks on disk
        self._pending_bytes = 0
        now = time.monotonic()
        self._last_flush = now
        self._last_metadata = now
        self._metadata_dirty = False
        self.closed = False
        self._stream.flush()
        self._write_metadata(final=False)

    # -- topics
    def add_topic(self, topic: str, type_name: str, offered_qos_profiles: Sequence[dict] = (),
                  type_description_hash: str = "", definition: str | None = None) -> TopicInfo:
        """Register a topic (an MCAP channel with its schema). Idempotent for the same topic."""
        if topic in self._topics:
            return self._topics[topic]
        if definition is None:
            definition = message_definition(type_name)
        type_name = "{}/{}/{}".format(*_split_type(type_name))
        schema_id = self._schemas.get(type_name)
        if schema_id is None:
            schema_id = self._writer.register_schema(type_name, SCHEMA_ENCODING, definition.encode())
            self._schemas[type_name] = schema_id
        profiles = parse_qos_profiles(list(offered_qos_profiles))
        metadata = {"offered_qos_profiles": dump_qos_profiles(profiles)}
        if type_description_hash:
            metadata["topic_type_hash"] = type_description_hash
        self._channel_ids[topic] = self._writer.register_channel(topic, MESSAGE_ENCODING, schema_id, metadata)
        info = TopicInfo(topic, type_name, MESSAGE_ENCODING, profiles, type_description_hash, 0, definition)
        self._topics[topic] = info
        self._has_header[topic] = starts_with_header(definition)
        self._sequence[topic] = 0
        self.counts[topic] = 0
        self._metadata_dirty = True
        return info

    @property
    def topics(self) -> dict[str, TopicInfo]:
        return dict(self._topics)

    # -- messages
    def write(self, topic: str, data: bytes, log_time: int, publish_time: int | None = None) -> None:
        """Append one serialized (CDR) message of a registered topic."""
        channel_id = self._channel_ids[topic]
        if publish_time is None:
            publish_time = (header_stamp_ns(data) if self._has_header[topic] else None) or log_time
        seq = self._sequence[topic] = self._sequence[topic] + 1
        self._writer.add_message(channel_id, log_time, data, publish_time, seq)
        self.counts[topic] += 1
        self.message_count += 1
        if self.start_time is None:
            self.start_time = log_time
        self.end_time = log_time if self.end_time is None else max(self.end_time, log_time)
        self._pending_bytes += len(data) + 31  # + the message record's header
        if self._pending_bytes >= self.chunk_size:
            self.flush()

    def tick(self, now: float | None = None) -> None:
        """Time-based upkeep: close and flush the chunk in progress after flush_period, and rewrite
        metadata.yaml after metadata_period. Cheap; call it from the recording loop."""
        now = time.monotonic() if now is None else now
        if self._pending_bytes and now - self._last_flush >= self.flush_period:
            self.flush()
        if self._metadata_dirty and now - self._last_metadata >= self.metadata_period:
            self._write_metadata(final=False)

    def flush(self) -> None:
        """Finish the chunk in progress and hand everything written so far to the OS."""
        if self.closed:
            return
        self._writer.flush()
        if self.fsync:
            os.fsync(self._stream.fileno())
        self._pending_bytes = 0
        self._last_flush = time.monotonic()
        self._flushed = (dict(self.counts), self.message_count, self.start_time, self.end_time)
        self._metadata_dirty = True

    def _write_metadata(self, final: bool) -> None:
        counts, total, start, end = ((self.counts, self.message_count, self.start_time, self.end_time)
                                     if final else self._flushed)
        self.custom_data[_CUSTOM_COMPLETE] = "true" if final else "false"
        data = build_metadata(
            [(self.file_name, start or 0, end or 0, total)],
            [(t, counts.get(name, 0)) for name, t in self._topics.items()],
            self.custom_data,
        )
        _write_yaml_atomic(self.path / METADATA_FILE, data)
        self._last_metadata = time.monotonic()
        self._metadata_dirty = False

    def close(self) -> None:
        """Write the summary section (indexes, statistics) and the final metadata.yaml. Idempotent."""
        if self.closed:
            return
        self.custom_data[_CUSTOM_COMPLETE] = "true"
        final = build_metadata(
            [(self.file_name, self.start_time or 0, self.end_time or 0, self.message_count)],
            [(t, self.counts.get(name, 0)) for name, t in self._topics.items()], self.custom_data)
        # As rosbag2's mcap plugin does: the bag's metadata also inside the file, for a bare .mcap.
        self._writer.add_metadata("rosbag2", {
            "serialized_metadata": yaml.safe_dump(final["rosbag2_bagfile_information"], sort_keys=False),
            "ROS_DISTRO": ROS_DISTRO,
        })
        self._writer.finish()
        self._stream.flush()
        if self.fsync:
            os.fsync(self._stream.fileno())
        self._stream.close()
        self.closed = True
        self._write_metadata(final=True)

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------------------------------------------- reader
@dataclass
class BagMessage:
    """One message read from a bag. `message` is the decoded message (mcap_ros2's dynamic type: attributes
    named as the .msg fields; uint8[] fields are bytes) when decoding was asked for, else None."""
    topic: str
    type: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes
    message: Any = None
    file: str = ""


def bag_files(path: str | os.PathLike) -> list[Path]:
    """The .mcap files of a bag directory (metadata.yaml's order, else sorted *.mcap) or [path] for a file."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f"no bag at {path}")
    meta = read_metadata(path)
    files = []
    if meta:
        for rel in meta.get("relative_file_paths") or []:
            candidate = path / Path(rel).name
            if candidate.is_file():
                files.append(candidate)
    extra = sorted(p for p in path.glob("*.mcap") if p not in files)
    return files + extra


def _expand(paths) -> list[Path]:
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    result = []
    for p in paths:
        result.extend(bag_files(p))
    return result


def _topic_matches(topic: str, wanted: set[str] | None) -> bool:
    if wanted is None:
        return True
    return topic in wanted or topic.rsplit("/", 1)[-1] in wanted


class BagReader:
    """Streaming, damage-tolerant reader over one or many bags (directories) or bare .mcap files.

        for m in BagReader(["run1", "run2/run2_0.mcap"], topics=["/hcrl/observation"]):
            m.message.episode, m.message.step, m.log_time

    Yields BagMessage in log-time order (each file in its stored order, which the recorder keeps in log-time
    order; files merged by log time). Each file is read record by record (no index needed, CRCs checked),
    so a file without summary (recorder killed) or truncated anywhere yields every message of its complete
    chunks, then a BagDamageWarning (on_damage='warn'; 'raise' -> BagDamageError, 'ignore'); the problems
    are listed in `.problems` afterwards. topics: full names or last components ('observation');
    decode=False skips decoding (message=None). start/end: log-time bounds (ns, end exclusive).
    """

    def __init__(self, paths, topics: Iterable[str] | None = None, *, decode: bool = True,
                 start: int | None = None, end: int | None = None, on_damage: str = "warn"):
        self.files = _expand(paths)
        self.wanted = set(topics) if topics is not None else None
        self.decode = decode
        self.start = start
        self.end = end
        if on_damage not in ("warn", "raise", "ignore"):
            raise ValueError("on_damage must be warn, raise or ignore")
        self.on_damage = on_damage
        self.problems: list[str] = []
        self.topics: dict[str, TopicInfo] = {}
        self.complete: dict[str, bool] = {}  # file -> summary and footer read intact

    def _problem(self, text: str) -> None:
        self.problems.append(text)
        if self.on_damage == "raise":
            raise BagDamageError(text)
        if self.on_damage == "warn":
            log.warning("%s", text)
            warnings.warn(text, BagDamageWarning, stacklevel=3)

    def iter_file(self, path: Path) -> Iterator[BagMessage]:
        """The messages of one .mcap file, in stored order, up to the first damage."""
        from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema
        from mcap.stream_reader import StreamReader

        try:
            stream = open(path, "rb")
            size = os.fstat(stream.fileno()).st_size
        except OSError as exc:
            self._problem(f"{path}: cannot open: {exc}")
            return
        decoders: dict[int, Any] = {}
        factory = None
        if self.decode:
            from mcap_ros2.decoder import DecoderFactory
            factory = DecoderFactory()  # caches by schema id: one per file
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        count = 0
        last_log = None
        order_warned = False
        saw_footer = saw_data_end = False
        file_str = str(path)
        self.complete[file_str] = False
        with stream:
            if size == 0:
                self._problem(f"{path}: empty file (the recorder was stopped before writing anything)")
                return
            records = StreamReader(stream, validate_crcs=True, record_size_limit=max(size, 1024)).records
            while True:
                offset = stream.tell()
                try:
                    record = next(records)
                except StopIteration:
                    break
                except Exception as exc:  # truncated or damaged: keep what was read
                    if saw_data_end:
                        what = "its summary section is damaged (all messages were read)"
                    elif offset >= size:
                        what = "it ends without a summary section (the recorder did not finish: killed?)"
                    else:
                        what = f"it is damaged or truncated at byte ~{offset} of {size}"
                    detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                    self._problem(f"{path}: {what}; read {count} messages up to there ({detail})")
                    return
                if isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is None:
                        self._problem(f"{path}: message on unknown channel {record.channel_id}; skipped")
                        continue
                    if not _topic_matches(channel.topic, self.wanted):
                        continue
                    if self.start is not None and record.log_time < self.start:
                        continue
                    if self.end is not None and record.log_time >= self.end:
                        continue
                    if last_log is not None and record.log_time < last_log and not order_warned:
                        order_warned = True
                        log.warning("%s: messages not stored in log-time order; order across files is "
                                    "approximate", path)
                    last_log = record.log_time if last_log is None else max(last_log, record.log_time)
                    schema = schemas.get(channel.schema_id)
                    decoded = None
                    if factory is not None:
                        decoder = decoders.get(channel.id)
                        if decoder is None:
                            try:
                                decoder = factory.decoder_for(channel.message_encoding, schema)
                            except Exception as exc:
                                decoder = None
                                self._problem(f"{path}: cannot decode {channel.topic}: {exc}")
                            decoders[channel.id] = decoder or (lambda data: None)
                            decoder = decoders[channel.id]
                        try:
                            decoded = decoder(record.data)
                        except Exception as exc:
                            self._problem(f"{path}: message {count} on {channel.topic} does not decode: {exc}")
                            continue
                    count += 1
                    self.topics[channel.topic].message_count += 1
                    yield BagMessage(channel.topic, schema.name if schema else "", record.log_time,
                                     record.publish_time, record.sequence, bytes(record.data), decoded,
                                     file_str)
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    if record.id not in channels:
                        channels[record.id] = record
                        self._note_channel(record, schemas.get(record.schema_id))
                elif isinstance(record, DataEnd):
                    saw_data_end = True
                elif isinstance(record, Footer):
                    saw_footer = True
                elif isinstance(record, Chunk):  # emit_chunks is off; never here
                    pass
        if saw_footer:
            self.complete[file_str] = True

    def _note_channel(self, channel, schema) -> None:
        if channel.topic in self.topics:
            return
        self.topics[channel.topic] = TopicInfo(
            channel.topic, schema.name if schema else "", channel.message_encoding,
            parse_qos_profiles(channel.metadata.get("offered_qos_profiles", "")),
            channel.metadata.get("topic_type_hash", ""), 0,
            schema.data.decode(errors="replace") if schema else "")

    def __iter__(self) -> Iterator[BagMessage]:
        if len(self.files) == 1:
            yield from self.iter_file(self.files[0])
            return
        yield from heapq.merge(*(self.iter_file(f) for f in self.files), key=lambda m: m.log_time)


def iter_messages(paths, topics: Iterable[str] | None = None, **kwargs) -> Iterator[BagMessage]:
    """Shorthand for iter(BagReader(paths, topics, **kwargs))."""
    return iter(BagReader(paths, topics, **kwargs))


_EPISODE_FIELDS = {
    "hcrl_msgs/msg/InstructionList": "instructions",
    "hcrl_msgs/msg/Observation": "observations",
    "hcrl_msgs/msg/Termination": "terminations",
    "hcrl_msgs/msg/SubtaskArguments": "subtasks",
    "hcrl_msgs/msg/Action": "actions",
    "hcrl_msgs/msg/EpisodeSummary": "summary",
}


@dataclass
class Episode:
    """One episode's decoded messages from one bag file (episode numbers restart with every env run)."""
    source: str
    episode: int
    instructions: Any = None  # the (latest) InstructionList of the episode
    observations: list = field(default_factory=list)
    terminations: list = field(default_factory=list)
    subtasks: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    summary: Any = None  # EpisodeSummary, None if the recording ended first
    duplicates: int = 0  # re-sent messages (same step again: the env re-sends an unanswered observation)

    @property
    def steps(self) -> list[int]:
        return [o.step for o in self.observations]

    @property
    def complete(self) -> bool:
        """Summary recorded, observations 0, 1, ..., n with no gap, only the last done, and one termination,
        subtask and action for every observation before it."""
        steps = self.steps
        if self.summary is None or not steps or steps != list(range(len(steps))):
            return False
        if not self.observations[-1].done or any(o.done for o in self.observations[:-1]):
            return False
        acted = steps[:-1]
        return all([m.step for m in getattr(self, name)] == acted
                   for name in ("terminations", "subtasks", "actions"))


def iter_episodes(paths, *, on_damage: str = "warn") -> Iterator[Episode]:
    """Episodes of one or many bags in log-time order, each once the recording has moved past it (its
    summary may be None if the recording was cut short). For the offline trainer: `for ep in iter_episodes(bags): if
    ep.complete: ...` (Observation.grid is bytes: np.frombuffer(o.grid, np.uint8).reshape(o.channels,
    o.height, o.width)). A recorder that joined late also gets up to 100 earlier summaries (transient_local):
    those come as episodes with a summary and no observations (complete False)."""
    # Messages of different topics (and publishers) are received in slightly different orders than they
    # were sent: the summary before the last observation, the last action after the next episode's first
    # observation (seen with `hcrl run`). So an episode is handed out only once its file has reached the
    # episode after next, or at the end; a message that comes later still is dropped and logged.
    open_episodes: dict[tuple[str, int], Episode] = {}
    handed_out: set[tuple[str, int]] = set()
    reader = BagReader(paths, topics=None, decode=True, on_damage=on_damage)
    for m in reader:
        kind = _EPISODE_FIELDS.get(m.type)
        if kind is None or m.message is None:
            continue
        number = int(m.message.episode)
        key = (m.file, number)
        ep = open_episodes.get(key)
        if ep is None:
            if key in handed_out:
                log.warning("%s: a %s of episode %d came after the episode was handed out; dropped",
                            m.file, m.type.rsplit("/", 1)[-1], number)
                continue
            done = [k for k in open_episodes if k[0] == m.file and k[1] < number - 1]
            for k in sorted(done, key=lambda k: k[1]):
                handed_out.add(k)
                yield open_episodes.pop(k)
            ep = open_episodes[key] = Episode(m.file, number)
        if kind == "summary":
            ep.summary = m.message
        elif kind == "instructions":
            ep.instructions = m.message
        else:
            items = getattr(ep, kind)
            if any(x.step == m.message.step for x in items[-3:]):  # a re-sent one: keep the first
                ep.duplicates += 1
            else:
                items.append(m.message)
    yield from sorted(open_episodes.values(), key=lambda e: (e.source, e.episode))


# ------------------------------------------------------------------------------------------------ inspect
@dataclass
class BagSummary:
    path: str
    kind: str  # "rosbag2 directory" or "mcap file"
    files: list
    file_sizes: dict
    complete: bool  # every file has its summary/footer and, for a directory, metadata.yaml says complete
    topics: dict
    message_count: int
    start_time: int
    end_time: int
    metadata: dict | None
    problems: list

    @property
    def duration_ns(self) -> int:
        return max(0, self.end_time - self.start_time) if self.message_count else 0

    @property
    def namespace(self) -> str | None:
        """The namespace the recorder ran in (custom_data), else the topics' common parent."""
        custom = (self.metadata or {}).get("custom_data") or {}
        if custom.get(_CUSTOM_NAMESPACE):
            return custom[_CUSTOM_NAMESPACE]
        parents = {t.rsplit("/", 1)[0] or "/" for t in self.topics}
        return parents.pop() if len(parents) == 1 else None


def _summary_of_file(path: Path):
    """(topics, count, start, end) from an intact summary section, or None."""
    from mcap.reader import SeekingReader

    try:
        with open(path, "rb") as f:
            summary = SeekingReader(f).get_summary()
    except Exception:
        return None
    if summary is None or summary.statistics is None:
        return None
    stats = summary.statistics
    topics = {}
    for cid, channel in summary.channels.items():
        schema = summary.schemas.get(channel.schema_id)
        topics[channel.topic] = TopicInfo(
            channel.topic, schema.name if schema else "", channel.message_encoding,
            parse_qos_profiles(channel.metadata.get("offered_qos_profiles", "")),
            channel.metadata.get("topic_type_hash", ""), int(stats.channel_message_counts.get(cid, 0)),
            schema.data.decode(errors="replace") if schema else "")
    return topics, stats.message_count, stats.message_start_time, stats.message_end_time


def inspect_bag(path: str | os.PathLike) -> BagSummary:
    """Topics (types, QoS, counts), times and completeness of a bag dir or bare .mcap, without decoding:
    from each file's summary section when intact, else by scanning its records (tolerantly)."""
    path = Path(path)
    files = bag_files(path)
    metadata = read_metadata(path) if path.is_dir() else None
    topics: dict[str, TopicInfo] = {}
    problems: list[str] = []
    total, start, end = 0, None, None
    complete = True
    for f in files:
        got = _summary_of_file(f)
        if got is None:
            complete = False
            reader = BagReader(f, decode=False, on_damage="ignore")
            count, f_start, f_end = 0, None, None
            for m in reader:
                count += 1
                f_start = m.log_time if f_start is None else min(f_start, m.log_time)
                f_end = m.log_time if f_end is None else max(f_end, m.log_time)
            problems.extend(reader.problems)
            if not reader.problems:
                problems.append(f"{f}: no summary section")
            f_topics = reader.topics
        else:
            f_topics, count, f_start, f_end = got
            if count == 0:
                f_start = f_end = None
        for name, info in f_topics.items():
            if name in topics:
                topics[name].message_count += info.message_count
            else:
                topics[name] = info
        total += count
        if f_start is not None:
            start = f_start if start is None else min(start, f_start)
            end = f_end if end is None else max(end, f_end)
    if not files:
        problems.append(f"{path}: no .mcap files")
        complete = False
    if path.is_dir():
        if metadata is None:
            complete = False
            problems.append(f"{path}: no readable {METADATA_FILE}")
        elif ((metadata.get("custom_data") or {}).get(_CUSTOM_COMPLETE) == "false"):
            complete = False
    return BagSummary(
        path=str(path), kind="rosbag2 directory" if path.is_dir() else "mcap file",
        files=[str(f) for f in files], file_sizes={str(f): f.stat().st_size for f in files},
        complete=complete, topics=topics, message_count=total, start_time=start or 0, end_time=end or 0,
        metadata=metadata, problems=problems,
    )


def _qos_text(profiles: list[dict]) -> str:
    if not profiles:
        return "-"
    texts = []
    for p in profiles:
        hist = p.get("history", "unknown")
        hist = f"{hist}({p.get('depth')})" if hist == "keep_last" else hist
        texts.append(f"{p.get('reliability')}/{p.get('durability')}" + ("" if hist == "unknown" else f"/{hist}"))
    uniq = sorted(set(texts))
    return ",".join(uniq) + (f" x{len(profiles)}" if len(profiles) > 1 else "")


def bag_report(path: str | os.PathLike) -> dict:
    """What `hcrl bag info` prints: inspect_bag plus episode statistics decoded from EpisodeSummary
    messages (one per finished episode) or, where a bag has none, from Observation messages."""
    summary = inspect_bag(path)
    by_type = {t.type: name for name, t in summary.topics.items()}
    summary_topics = [n for n, t in summary.topics.items() if t.type == "hcrl_msgs/msg/EpisodeSummary"]
    obs_topics = [n for n, t in summary.topics.items() if t.type == "hcrl_msgs/msg/Observation"]
    episodes = {"source": None, "episodes": 0, "steps": 0, "successes": 0, "success_rate": None,
                "mean_return": None, "aborted": 0, "episodes_seen": 0}
    reader = BagReader(path, topics=summary_topics + obs_topics, on_damage="ignore")
    ends: dict[int, tuple] = {}
    returns = []
    seen = set()
    obs_steps = 0
    obs_seen: set = set()
    obs_ends: dict[int, tuple] = {}
    for m in reader:
        msg = m.message
        if msg is None:
            continue
        if m.type == "hcrl_msgs/msg/EpisodeSummary":
            ends[msg.episode] = (msg.steps, bool(msg.success), float(msg.episode_return), bool(msg.aborted))
        else:
            seen.add(msg.episode)
            if msg.step > 0 and (msg.episode, msg.step) not in obs_seen:  # (re-sent ones once)
                obs_steps += 1
            obs_seen.add((msg.episode, msg.step))
            if msg.done:
                obs_ends[msg.episode] = (msg.step, bool(msg.success), float(msg.episode_return), False)
    source = ends if ends else obs_ends
    if ends:
        episodes["source"] = "episode_summary"
    elif obs_topics:
        episodes["source"] = "observation"
    if source:
        episodes["episodes"] = len(source)
        episodes["steps"] = int(sum(v[0] for v in source.values()))
        episodes["successes"] = int(sum(v[1] for v in source.values()))
        episodes["aborted"] = int(sum(v[3] for v in source.values()))
        episodes["success_rate"] = episodes["successes"] / len(source)
        returns = [v[2] for v in source.values()]
        episodes["mean_return"] = sum(returns) / len(returns)
    episodes["episodes_seen"] = len(seen) if seen else len(source)
    episodes["observation_steps"] = obs_steps
    start = summary.start_time
    return {
        "path": summary.path,
        "kind": summary.kind,
        "storage_identifier": STORAGE_ID,
        "complete": summary.complete,
        "files": [{"path": f, "size": summary.file_sizes[f]} for f in summary.files],
        "message_count": summary.message_count,
        "start_time_ns": start,
        "end_time_ns": summary.end_time,
        "duration_s": summary.duration_ns / 1e9,
        "namespace": summary.namespace,
        "topics": [
            {"name": name, "type": t.type, "message_count": t.message_count,
             "qos": _qos_text(t.offered_qos_profiles), "offered_qos_profiles": t.offered_qos_profiles,
             "type_description_hash": t.type_description_hash}
            for name, t in sorted(summary.topics.items())
        ],
        **episodes,
        # the decoding pass meets the same damage again: report each file's damage once
        "warnings": summary.problems + [p for p in reader.problems
                                        if not any(q.split(": ", 1)[0] == p.split(": ", 1)[0]
                                                   for q in summary.problems)],
        "_by_type": by_type,
    }


def format_report(report: dict) -> str:
    def size(n):
        for unit in ("B", "KiB", "MiB", "GiB"):
            if n < 1024 or unit == "GiB":
                return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
            n /= 1024

    start = report["start_time_ns"]
    when = (datetime.fromtimestamp(start / 1e9, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f UTC")
            if start else "-")
    lines = [
        f"bag:         {report['path']} ({report['kind']}, {STORAGE_ID}, "
        f"{'complete' if report['complete'] else 'INCOMPLETE'})",
        "files:       " + ", ".join(f"{Path(f['path']).name} ({size(f['size'])})" for f in report["files"]),
        f"duration:    {report['duration_s']:.3f} s",
        f"start:       {when} ({start} ns)",
        f"messages:    {report['message_count']}",
    ]
    if report["source"]:
        rate = report["success_rate"]
        lines.append(
            f"episodes:    {report['episodes']} finished ({report['episodes_seen']} seen), "
            f"steps {report['steps']}, success {report['successes']}/{report['episodes']}"
            + (f" = {100 * rate:.1f} %" if rate is not None else "")
            + (f", mean return {report['mean_return']:.2f}" if report["mean_return"] is not None else "")
            + (f", aborted {report['aborted']}" if report["aborted"] else "")
            + f"  [from {report['source']}]")
    else:
        lines.append("episodes:    - (no EpisodeSummary or Observation topic)")
    lines.append("topics:")
    width = max([len(t["name"]) for t in report["topics"]] + [5])
    twidth = max([len(t["type"]) for t in report["topics"]] + [4])
    for t in report["topics"]:
        lines.append(f"  {t['name']:<{width}}  {t['type']:<{twidth}}  {t['message_count']:>8}  {t['qos']}")
    for w in report["warnings"]:
        lines.append(f"warning:     {w}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------- repair
def repair_bag(path: str | os.PathLike, output: str | os.PathLike | None = None) -> dict:
    """Rewrite the readable messages of a (killed or truncated) bag as a complete bag, so that tools which
    need an indexed file (rosbags, ros2 bag) read it. Writes to `output` (a new bag directory), or by default
    in place: the damaged file is kept beside as <file>.damaged. Returns {'messages', 'problems', 'path'}."""
    src = Path(path)
    summary = inspect_bag(src)
    custom = dict((summary.metadata or {}).get("custom_data") or {})
    custom.pop(_CUSTOM_COMPLETE, None)
    custom["hcrl_repaired"] = "true"
    in_place = output is None
    dest = Path(output) if output else src.with_name(src.name + ".repairing")
    reader = BagReader(src, decode=False, on_damage="ignore")
    count = 0
    writer = BagWriter(dest, name=(src.name if src.is_dir() else src.stem.rsplit("_", 1)[0]),
                       custom_data=custom)
    try:
        for m in reader:
            if m.topic not in writer.topics:
                t = reader.topics[m.topic]
                writer.add_topic(m.topic, t.type, t.offered_qos_profiles, t.type_description_hash,
                                 t.definition or None)
            writer.write(m.topic, m.data, m.log_time, m.publish_time)
            count += 1
    finally:
        writer.close()
    if in_place:
        if src.is_dir():
            for f in bag_files(src):
                os.replace(f, f.with_name(f.name + ".damaged"))
            for f in dest.iterdir():
                os.replace(f, src / f.name)
            dest.rmdir()
            final = src
        else:
            os.replace(src, src.with_name(src.name + ".damaged"))
            os.replace(writer.file_path, src)
            for f in dest.iterdir():
                f.unlink()
            dest.rmdir()
            final = src
    else:
        final = dest
    return {"path": str(final), "messages": count, "problems": reader.problems}


# --------------------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`hcrl bag info|repair|bench` (registered in hcrl_ros/cli.py)."""
    sub = parser.add_subparsers(dest="bag_command", required=True, metavar="SUBCOMMAND")
    info = sub.add_parser("info", help="episodes, steps, success rate, topics, counts, duration of a bag",
                          description="Summarise a bag directory or bare .mcap file (also a damaged one).")
    info.add_argument("bag", help="bag directory or .mcap file")
    info.add_argument("--json", action="store_true", help="print one JSON object")
    rep = sub.add_parser("repair", help="rewrite a killed/truncated bag's readable messages as a complete bag",
                         description=repair_bag.__doc__.splitlines()[0])
    rep.add_argument("bag", help="bag directory or .mcap file")
    rep.add_argument("--output", "-o", default=None, help="write a new bag directory here instead of in place")
    bench = sub.add_parser("bench", help="recorder throughput: messages/s written from a flood publisher",
                           description="Start the recorder node, publish Observation messages at it (acknowledged "
                                       "windows: lossless; then a flood), report messages/s recorded and lost, "
                                       "beside the bag writer's own speed without DDS.")
    bench.add_argument("--seconds", type=float, default=3.0, help="flood duration (default 3)")
    bench.add_argument("--rate", type=float, default=0.0,
                       help="pace the second run at this many msg/s instead of flooding (default 0: flood)")
    bench.add_argument("--modes", default="acked,flood", help="runs: acked (lossless), flood (default both)")
    bench.add_argument("--keep", action="store_true", help="keep the bags (their directory is printed)")
    bench.add_argument("--compression", default="zstd", help="zstd, lz4 or none (default zstd)")
    bench.add_argument("--json", action="store_true", help="print one JSON object")


def main(args) -> int:
    if args.bag_command == "info":
        report = bag_report(args.bag)
        report.pop("_by_type", None)
        if args.json:
            print(json.dumps(report, indent=2))
        else:
            print(format_report(report))
        return 0
    if args.bag_command == "repair":
        result = repair_bag(args.bag, args.output)
        for p in result["problems"]:
            print(f"warning: {p}", file=sys.stderr)
        print(f"repaired: {result['messages']} messages -> {result['path']}")
        return 0
    if args.bag_command == "bench":
        from hcrl_ros.ros.recorder_node import bench_recorder, format_bench

        result = bench_recorder(seconds=args.seconds, rate=args.rate, compression=args.compression,
                                modes=tuple(m for m in args.modes.split(",") if m), keep=args.keep)
        print(json.dumps(result, indent=2) if args.json else format_bench(result))
        return 0
    raise SystemExit(f"unknown bag subcommand {args.bag_command}")


__all__ = [
    "BagWriter", "BagReader", "BagMessage", "BagSummary", "TopicInfo", "BagDamageWarning", "BagDamageError",
    "Episode", "iter_episodes", "iter_messages", "inspect_bag", "bag_report", "format_report", "repair_bag", "bag_files", "read_metadata",
    "build_metadata", "message_definition", "starts_with_header", "header_stamp_ns", "qos_to_dict",
    "qos_profile_from_dict", "dump_qos_profiles", "parse_qos_profiles", "METADATA_FILE", "ROSBAG2_VERSION",
]
