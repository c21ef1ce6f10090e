"""The rosbag2 bag format as this project writes and reads it: names, message definitions, QoS, metadata.

A bag is what `ros2 bag record -s mcap` (Jazzy) leaves:

    BAG/metadata.yaml       rosbag2_bagfile_information, version 9, storage_identifier mcap
    BAG/<name>_0.mcap       profile ros2; channels: message_encoding cdr, metadata offered_qos_profiles
                            (+ topic_type_hash); schemas: encoding ros2msg, name pkg/msg/Type, data = the
                            .msg text with every dependency appended after 80 '=' and 'MSG: <type>', the
                            type spelled as the field spells it (message_definition)

`offered_qos_profiles` is the same YAML in metadata.yaml (a list, version 9) and in the channel metadata
(that list dumped as a YAML string): rosbags returns no messages, silently, for a topic where the two differ.
No rclpy here: the rclpy QoSProfile of a recorded dict is `hcrl_ros.ros.qos.qos_profile_from_dict`.
"""
from __future__ import annotations

import os
import re
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import yaml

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
CUSTOM_COMPLETE = "hcrl_complete"  # custom_data: "false" until the writer has closed the bag
CUSTOM_NAMESPACE = "hcrl_namespace"

# rosbag2's list lacks wstring (it falls back to .idl for a message with one); rosidl has it as a primitive.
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
    package, _, name = split_type(type_name)
    candidates = [d / package / "msg" / f"{name}.msg" for d in _share_dirs(search)]
    if package == "hcrl_msgs":  # the source tree, for a checkout whose interface package is not built yet
        candidates.append(Path(__file__).resolve().parents[2] / "msg_schemas" / "msg" / f"{name}.msg")
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError(f"no .msg file for {type_name} in {[str(c.parent) for c in candidates]}")


def split_type(type_name: str) -> tuple[str, str, str]:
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


def _dependency(token: str, package: str) -> str | None:
    """The dependency a field type token names, spelled as rosbag2 spells it: 'std_msgs/Header[]' ->
    'std_msgs/Header', 'Foo' (in package pkg) -> 'pkg/Foo'; None for a primitive ('float32[]', 'string<=5')."""
    base = re.sub(r"\[.*\]$", "", token)
    base = re.sub(r"<=\d+$", "", base)
    if base in _PRIMITIVES:
        return None
    return base if "/" in base else f"{package}/{base}"


def message_definition(type_name: str, search: Sequence[str | os.PathLike] = ()) -> str:
    """The full ros2msg text of `type_name` ('pkg/msg/Type') exactly as rosbag2 stores it in an MCAP schema
    (rosbag2_cpp LocalMessageDefinitionSource::get_full_text): the .msg text, then for each dependency -- a
    message's own in sorted order, depth first, each once -- '\n', a line of 80 '=', 'MSG: <the type as the
    field spells it>' (e.g. 'MSG: std_msgs/Header'; Foxglove finds a field's type by that name) and the
    dependency's full text. The .msg files are looked up under AMENT_PREFIX_PATH, the venv's share/ and (for
    hcrl_msgs) the repository's msg_schemas/."""
    seen: set[str] = set()

    def text_of(name: str, depth: int) -> str:
        if depth > 32:
            raise RecursionError(f"message definition of {type_name} nests too deeply")
        package, _, _ = split_type(name)
        text = _msg_file(name, search).read_text()
        result = text
        for dep in sorted({d for d in (_dependency(t, package) for t in _field_types(text)) if d}):
            if dep not in seen:
                seen.add(dep)
                result += "\n" + DEFINITION_SEPARATOR + f"MSG: {dep}\n" + text_of(dep, depth + 1)
        return result

    return text_of(type_name, 0)


def starts_with_header(definition: str) -> bool:
    """True when the first field of a (full) message definition is a std_msgs/Header."""
    root = definition.split(DEFINITION_SEPARATOR, 1)[0]
    types = _field_types(root)
    return bool(types) and types[0] in ("std_msgs/Header", "std_msgs/msg/Header")


_STAMP = {True: struct.Struct("<iI"), False: struct.Struct(">iI")}  # by "little-endian CDR" (struct: the hot path)


def header_stamp_ns(data: bytes | memoryview) -> int | None:
    """Stamp (ns) of a CDR-serialized message whose first field is std_msgs/Header: sec (int32) and nanosec
    (uint32) right after the 4-byte encapsulation header. None when unset (0) or unreadable."""
    if len(data) < 12:
        return None
    sec, nsec = _STAMP[bool(data[1] & 1)].unpack_from(data, 4)
    if sec < 0 or nsec >= 1_000_000_000 or (sec == 0 and nsec == 0):
        return None
    return sec * 1_000_000_000 + nsec


# ---------------------------------------------------------------------------------------------------- QoS
def duration_dict(value) -> dict:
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
        "deadline": duration_dict(profile.deadline),
        "lifespan": duration_dict(profile.lifespan),
        "liveliness": _policy_name(profile.liveliness),
        "liveliness_lease_duration": duration_dict(profile.liveliness_lease_duration),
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
            d[key] = duration_dict(d.get(key, INFINITE_DURATION))
        d["avoid_ros_namespace_conventions"] = bool(d.get("avoid_ros_namespace_conventions", False))
        result.append(d)
    return result


# ----------------------------------------------------------------------------------------------- metadata
def read_metadata(bag_dir: str | os.PathLike) -> dict | None:
    """The rosbag2_bagfile_information mapping of BAG/metadata.yaml, or None if missing or unreadable."""
    path = Path(bag_dir) / METADATA_FILE
    try:
        data = yaml.safe_load(path.read_text())
        return data["rosbag2_bagfile_information"]
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return None


def write_yaml_atomic(path: Path, data: dict) -> None:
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
