"""BagWriter: one rosbag2 bag directory (metadata.yaml + <name>_0.mcap), written crash-safe.

Messages go into MCAP chunks of `chunk_size` bytes (or whatever arrived within `flush_period` seconds); each
finished chunk is written and flushed to the OS at once, so a SIGKILL loses only the chunk in progress.
metadata.yaml is written at open and rewritten (atomically) every `metadata_period` seconds with the counts of
the chunks already on disk; `custom_data.hcrl_complete` says "false" until close() has written the summary
section and the final metadata. (The readers never need metadata.yaml: see reader.py.)

The MCAP records are written here, not by mcap.writer.Writer: a message is one struct.pack into the chunk in
progress and one index entry (about 2 us, against 12 us through mcap's Writer, whose per-message dataclass and
record builder were the recorder's largest cost; docs/design.md §6). The other records (chunks, indexes, summary)
are mcap.records', and the file is what mcap's Writer writes: chunked, message indexes, a summary with schemas,
channels, statistics, chunk and metadata indexes, summary offsets and a footer CRC.
"""
from __future__ import annotations

import os
import struct
import time
import zlib
from pathlib import Path
from types import MappingProxyType
from typing import Mapping, Sequence

import yaml
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Metadata, MetadataIndex, Schema,
                          Statistics, SummaryOffset)

from .format import (CUSTOM_COMPLETE, DEFAULT_CHUNK_SIZE, DEFAULT_FLUSH_PERIOD, DEFAULT_METADATA_PERIOD, LIBRARY,
                     MESSAGE_ENCODING, METADATA_FILE, PROFILE, ROS_DISTRO, SCHEMA_ENCODING, TopicInfo, build_metadata,
                     dump_qos_profiles, header_stamp_ns, message_definition, parse_qos_profiles, split_type,
                     starts_with_header, write_yaml_atomic)

COMPRESSIONS = ("zstd", "lz4", "none")  # of the MCAP chunks
MCAP_MAGIC = b"\x89MCAP0\r\n"
# A Message record's head: opcode, record length, channel id, sequence, log time, publish time.
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = _MESSAGE_HEAD.size - 9  # the record length counts what follows opcode and length
_MESSAGE_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, bytes of (log time, offset) pairs


def _compressor(compression: str):
    """(the Chunk record's compression name, bytes -> compressed bytes or None for none)."""
    if compression == "zstd":
        import zstandard

        return "zstd", zstandard.ZstdCompressor().compress
    if compression == "lz4":
        import lz4.frame

        return "lz4", lz4.frame.compress
    return "", None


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
        self._compression, self._compress = _compressor(compression)
        self._stream = open(self.file_path, "wb")
        head = RecordBuilder()
        Header(profile=PROFILE, library=LIBRARY).write(head)
        self._stream.write(MCAP_MAGIC + head.end())
        # The chunk in progress: its records (schemas and channels as they come, then messages), each channel's
        # log time, offset, log time, offset... index entries, its first and last log time.
        self._chunk = bytearray()
        self._chunk_index: dict[int, list[int]] = {}
        self._chunk_start = self._chunk_end = 0
        self._schema_records: list[Schema] = []
        self._channel_records: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, TopicInfo] = {}
        self._channel_ids: dict[str, int] = {}
        self._has_header: dict[str, bool] = {}
        self.counts: dict[str, int] = {}
        self.message_count = 0
        self.start_time: int | None = None
        self.end_time: int | None = None
        self._flushed = ({}, 0, None, None)  # (counts, message_count, start, end) of the chunks on disk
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
            schema_id = self._schemas[type_name] = len(self._schemas) + 1
            self._add_record(self._schema_records, Schema(id=schema_id, name=type_name, encoding=SCHEMA_ENCODING,
                                                          data=definition.encode()))
        profiles = parse_qos_profiles(list(offered_qos_profiles))
        metadata = {"offered_qos_profiles": dump_qos_profiles(profiles)}
        if type_description_hash:
            metadata["topic_type_hash"] = type_description_hash
        channel_id = self._channel_ids[topic] = len(self._channel_ids) + 1
        self._add_record(self._channel_records, Channel(id=channel_id, topic=topic, message_encoding=MESSAGE_ENCODING,
                                                        schema_id=schema_id, metadata=metadata))
        info = TopicInfo(topic, type_name, MESSAGE_ENCODING, profiles, type_description_hash, 0, definition)
        self._topics[topic] = info
        self._has_header[topic] = starts_with_header(definition)
        self.counts[topic] = 0
        self._metadata_dirty = True
        return info

    def _add_record(self, summary: list, record) -> None:
        """A schema or channel: into the chunk in progress (as mcap's Writer does) and, at close, the summary."""
        summary.append(record)
        builder = RecordBuilder()
        record.write(builder)
        self._chunk += builder.end()

    @property
    def topics(self) -> Mapping[str, TopicInfo]:
        """The registered topics (a read-only view: `topic in writer.topics` is checked per message)."""
        return MappingProxyType(self._topics)

    # -- messages
    def write(self, topic: str, data: bytes, log_time: int, publish_time: int | None = None) -> None:
        """Append one serialized (CDR) message of a registered topic."""
        channel_id = self._channel_ids[topic]
        if publish_time is None:
            publish_time = (header_stamp_ns(data) if self._has_header[topic] else None) or log_time
        seq = self.counts[topic] = self.counts[topic] + 1  # the topic's messages so far, from 1
        entries = self._chunk_index.get(channel_id)
        if entries is None:
            entries = self._chunk_index[channel_id] = []
            if len(self._chunk_index) == 1:
                self._chunk_start = log_time
        entries += (log_time, len(self._chunk))
        self._chunk += _MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIELDS + len(data), channel_id, seq, log_time,
                                          publish_time)
        self._chunk += data
        if log_time > self._chunk_end:
            self._chunk_end = log_time
        self.message_count += 1
        if self.start_time is None:
            self.start_time = self.end_time = log_time
        elif log_time > self.end_time:
            self.end_time = log_time
        if len(self._chunk) >= self.chunk_size:
            self.flush()

    def tick(self, now: float | None = None) -> None:
        """Time-based upkeep: close and flush the chunk in progress after flush_period, and rewrite
        metadata.yaml after metadata_period. Cheap; call it from the recording loop."""
        now = time.monotonic() if now is None else now
        if self._chunk_index and now - self._last_flush >= self.flush_period:
            self.flush()
        if self._metadata_dirty and now - self._last_metadata >= self.metadata_period:
            self._write_metadata(final=False)

    def flush(self) -> None:
        """Finish the chunk in progress and hand everything written so far to the OS."""
        if self.closed:
            return
        self._write_chunk()
        self._stream.flush()
        if self.fsync:
            os.fsync(self._stream.fileno())
        self._last_flush = time.monotonic()
        self._flushed = (dict(self.counts), self.message_count, self.start_time, self.end_time)
        self._metadata_dirty = True

    def _write_chunk(self) -> None:
        """The chunk in progress as a Chunk record and its MessageIndex records (nothing without messages: its
        schemas and channels wait for the next)."""
        if not self._chunk_index:
            return
        data = bytes(self._chunk)
        compressed = self._compress(data) if self._compress else data
        start = self._stream.tell()
        out = RecordBuilder()
        Chunk(compression=self._compression, data=compressed, message_start_time=self._chunk_start,
              message_end_time=self._chunk_end, uncompressed_crc=zlib.crc32(data), uncompressed_size=len(data)
              ).write(out)
        chunk_length = out.count
        index_offsets = {}
        for channel_id, entries in self._chunk_index.items():
            index_offsets[channel_id] = start + out.count
            pairs = struct.pack(f"<{len(entries)}Q", *entries)
            out.write(_MESSAGE_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + len(pairs), channel_id, len(pairs)) + pairs)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=self._chunk_start, message_end_time=self._chunk_end, chunk_start_offset=start,
            chunk_length=chunk_length, message_index_offsets=index_offsets,
            message_index_length=out.count - chunk_length, compression=self._compression,
            compressed_size=len(compressed), uncompressed_size=len(data)))
        self._stream.write(out.end())
        self._chunk = bytearray()
        self._chunk_index = {}
        self._chunk_start = self._chunk_end = 0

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
        self._write_chunk()
        self._write_metadata_record("rosbag2", {
            "serialized_metadata": yaml.safe_dump(final["rosbag2_bagfile_information"], sort_keys=False),
            "ROS_DISTRO": ROS_DISTRO,
        })
        self._write_summary()
        self._stream.flush()
        if self.fsync:
            os.fsync(self._stream.fileno())
        self._stream.close()
        self.closed = True
        self._write_metadata(final=True)

    def _write_metadata_record(self, name: str, metadata: dict[str, str]) -> None:
        out = RecordBuilder()
        Metadata(name=name, metadata=metadata).write(out)
        self._metadata_indexes.append(MetadataIndex(offset=self._stream.tell(), length=out.count, name=name))
        self._stream.write(out.end())

    def _write_summary(self) -> None:
        """DataEnd, then the summary section (each group with its SummaryOffset), the footer and the magic."""
        out = RecordBuilder()
        DataEnd(data_section_crc=0).write(out)  # 0: not computed (as mcap's Writer by default)
        self._stream.write(out.end())
        summary_start = self._stream.tell()
        channel_counts = {self._channel_ids[t]: n for t, n in self.counts.items()}
        statistics = Statistics(
            message_count=self.message_count, schema_count=len(self._schema_records),
            channel_count=len(self._channel_records), attachment_count=0,
            metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
            message_start_time=self.start_time or 0, message_end_time=self.end_time or 0,
            channel_message_counts=channel_counts)
        offsets = []
        for opcode, records in ((Opcode.SCHEMA, self._schema_records), (Opcode.CHANNEL, self._channel_records),
                                (Opcode.STATISTICS, [statistics]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                                (Opcode.METADATA_INDEX, self._metadata_indexes)):
            group_start = out.count
            for record in records:
                record.write(out)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start,
                                         group_length=out.count - group_start))
        summary_offset_start = summary_start + out.count
        for offset in offsets:
            offset.write(out)
        summary = out.end()
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
               summary_crc=zlib.crc32(footer_head, zlib.crc32(summary))).write(out)
        self._stream.write(summary + out.end() + MCAP_MAGIC)

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
