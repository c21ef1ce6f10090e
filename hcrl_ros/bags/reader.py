"""Streaming, damage-tolerant reading of bags (directories) and bare .mcap files, with no rclpy: messages are
decoded by `mcap_ros2` from the message definitions stored in the file itself.
"""
from __future__ import annotations

import heapq
import logging
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

from .format import BagDamageError, BagDamageWarning, TopicInfo, parse_qos_profiles, read_metadata

log = logging.getLogger("hcrl_ros.bags")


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


class _FileRead:
    """What reading one .mcap file has met so far: its schemas, channels and decoders, and how far it got."""

    def __init__(self, path: Path, decode: bool):
        self.path, self.name = path, str(path)
        self.factory = None
        if decode:
            from mcap_ros2.decoder import DecoderFactory
            self.factory = DecoderFactory()  # caches by schema id: one per file
        self.decoders: dict[int, Any] = {}
        self.schemas: dict[int, Any] = {}
        self.channels: dict[int, Any] = {}
        self.count = 0  # messages yielded
        self.last_log = None
        self.order_warned = False
        self.saw_footer = self.saw_data_end = False

    def damage(self, offset: int, size: int) -> str:
        """What a record that does not read at `offset` says about the file."""
        if self.saw_data_end:
            return "its summary section is damaged (all messages were read)"
        if offset >= size:
            return "it ends without a summary section (the recorder did not finish: killed?)"
        return f"it is damaged or truncated at byte ~{offset} of {size}"


class BagReader:
    """Streaming, damage-tolerant reader over one or many bags (directories) or bare .mcap files.

        for m in BagReader(["run1", "run2/run2_0.mcap"], topics=["/hcrl/observation"]):
            m.message.episode, m.message.step, m.log_time

    Yields BagMessage in log-time order (each file in its stored order, which the recorder keeps in log-time
    order; files merged by log time). Each file is read record by record (no index needed, CRCs checked),
    so a file without summary (recorder killed) or truncated anywhere yields every message of its complete
    chunks, then a BagDamageWarning (on_damage='warn'; 'raise' -> BagDamageError, 'ignore'); the problems
    are listed in `.problems` afterwards. topics: full names or last components ('observation'); types:
    message types ('hcrl_msgs/msg/Observation'), the others skipped undecoded; decode=False skips decoding
    (message=None). start/end: log-time bounds (ns, end exclusive).
    """

    def __init__(self, paths, topics: Iterable[str] | None = None, *, types: Iterable[str] | None = None,
                 decode: bool = True, start: int | None = None, end: int | None = None, on_damage: str = "warn"):
        self.files = _expand(paths)
        self.wanted = set(topics) if topics is not None else None
        self.types = set(types) if types is not None else None
        self.decode = decode
        self.start = start
        self.end = end
        if on_damage not in ("warn", "raise", "ignore"):
            raise ValueError("on_damage must be warn, raise or ignore")
        self.on_damage = on_damage
        self.problems: list[str] = []
        self.topics: dict[str, TopicInfo] = {}
        self.complete: dict[str, bool] = {}  # file -> summary and footer read intact

    def _problem(self, text: str, stacklevel: int = 3) -> None:
        # stacklevel: the warning points at the code that iterates the reader, whichever method met the damage
        self.problems.append(text)
        if self.on_damage == "raise":
            raise BagDamageError(text)
        if self.on_damage == "warn":
            log.warning("%s", text)
            warnings.warn(text, BagDamageWarning, stacklevel=stacklevel)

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
        file = _FileRead(path, self.decode)
        self.complete[file.name] = False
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
                    detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                    self._problem(f"{path}: {file.damage(offset, size)}; read {file.count} messages up to there "
                                  f"({detail})")
                    return
                if isinstance(record, Message):
                    message = self._message(file, record)
                    if message is not None:
                        yield message
                elif isinstance(record, Schema):
                    file.schemas[record.id] = record
                elif isinstance(record, Channel):
                    if record.id not in file.channels:
                        file.channels[record.id] = record
                        self._note_channel(record, file.schemas.get(record.schema_id))
                elif isinstance(record, DataEnd):
                    file.saw_data_end = True
                elif isinstance(record, Footer):
                    file.saw_footer = True
                elif isinstance(record, Chunk):  # emit_chunks is off; never here
                    pass
        if file.saw_footer:
            self.complete[file.name] = True

    def _selected(self, topic: str, schema, log_time: int) -> bool:
        if not _topic_matches(topic, self.wanted) or (
                self.types is not None and (schema is None or schema.name not in self.types)):
            return False
        if self.start is not None and log_time < self.start:
            return False
        return self.end is None or log_time < self.end

    def _message(self, file: _FileRead, record) -> BagMessage | None:
        """The BagMessage of a Message record of `file`, decoded unless decode=False; None: skipped."""
        channel = file.channels.get(record.channel_id)
        if channel is None:
            self._problem(f"{file.path}: message on unknown channel {record.channel_id}; skipped", stacklevel=4)
            return None
        schema = file.schemas.get(channel.schema_id)
        if not self._selected(channel.topic, schema, record.log_time):
            return None
        if file.last_log is not None and record.log_time < file.last_log and not file.order_warned:
            file.order_warned = True
            log.warning("%s: messages not stored in log-time order; order across files is "
                        "approximate", file.path)
        file.last_log = record.log_time if file.last_log is None else max(file.last_log, record.log_time)
        decoded = None
        if file.factory is not None:
            decoder = file.decoders.get(channel.id)
            if decoder is None:
                try:
                    decoder = file.factory.decoder_for(channel.message_encoding, schema)
                except Exception as exc:
                    decoder = None
                    self._problem(f"{file.path}: cannot decode {channel.topic}: {exc}", stacklevel=4)
                file.decoders[channel.id] = decoder or (lambda data: None)
                decoder = file.decoders[channel.id]
            try:
                decoded = decoder(record.data)
            except Exception as exc:
                self._problem(f"{file.path}: message {file.count} on {channel.topic} does not decode: {exc}",
                              stacklevel=4)
                return None
        file.count += 1
        self.topics[channel.topic].message_count += 1
        return BagMessage(channel.topic, schema.name if schema else "", record.log_time,
                          record.publish_time, record.sequence, bytes(record.data), decoded, file.name)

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
