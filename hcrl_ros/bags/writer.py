"""BagWriter: one rosbag2 bag directory (metadata.yaml + <name>_0.mcap), written crash-safe.

Messages go into MCAP chunks of `chunk_size` bytes (or whatever arrived within `flush_period` seconds); each
finished chunk is written and flushed to the OS at once, so a SIGKILL loses only the chunk in progress.
metadata.yaml is written at open and rewritten (atomically) every `metadata_period` seconds with the counts of
the chunks already on disk; `custom_data.hcrl_complete` says "false" until close() has written the summary
section and the final metadata. (The readers never need metadata.yaml: see reader.py.)
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Sequence

import yaml

from .format import (CUSTOM_COMPLETE, DEFAULT_CHUNK_SIZE, DEFAULT_FLUSH_PERIOD, DEFAULT_METADATA_PERIOD, LIBRARY,
                     MESSAGE_ENCODING, METADATA_FILE, PROFILE, ROS_DISTRO, SCHEMA_ENCODING, TopicInfo, build_metadata,
                     dump_qos_profiles, header_stamp_ns, message_definition, parse_qos_profiles, split_type,
                     starts_with_header, write_yaml_atomic)

COMPRESSIONS = ("zstd", "lz4", "none")  # of the MCAP chunks (mcap's CompressionType, by name)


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

        if compression not in COMPRESSIONS:  # before anything is created: a bad option leaves nothing behind
            raise ValueError(f"unknown compression {compression!r} (one of: {', '.join(COMPRESSIONS)})")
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
        self.custom_data = {CUSTOM_COMPLETE: "false", **{k: str(v) for k, v in (custom_data or {}).items()}}
        comp = CompressionType[compression.upper()]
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
        type_name = "{}/{}/{}".format(*split_type(type_name))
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
        self.custom_data[CUSTOM_COMPLETE] = "true" if final else "false"
        data = build_metadata(
            [(self.file_name, start or 0, end or 0, total)],
            [(t, counts.get(name, 0)) for name, t in self._topics.items()],
            self.custom_data,
        )
        write_yaml_atomic(self.path / METADATA_FILE, data)
        self._last_metadata = time.monotonic()
        self._metadata_dirty = False

    def close(self) -> None:
        """Write the summary section (indexes, statistics) and the final metadata.yaml. Idempotent."""
        if self.closed:
            return
        self.custom_data[CUSTOM_COMPLETE] = "true"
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
