"""What is in a bag, without ROS: `inspect_bag` (topics, counts, QoS, completeness, no decoding), `bag_report`
(that plus episodes, steps, success: what `hcrl bag info` prints) and `repair_bag` (a killed or truncated
bag's readable messages rewritten as a complete bag).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from .episodes import OBSERVATION_TYPES, EpisodeGrouping
from .format import CUSTOM_COMPLETE, CUSTOM_NAMESPACE, METADATA_FILE, STORAGE_ID, TopicInfo, parse_qos_profiles, read_metadata
from .reader import BagReader, bag_files
from .writer import BagWriter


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
        if custom.get(CUSTOM_NAMESPACE):
            return custom[CUSTOM_NAMESPACE]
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
        elif ((metadata.get("custom_data") or {}).get(CUSTOM_COMPLETE) == "false"):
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
    messages (one per finished or aborted episode; the aborted ones counted apart) or, where a bag has none,
    from Observation messages."""
    summary = inspect_bag(path)
    summary_topics = [n for n, t in summary.topics.items() if t.type == "hcrl_msgs/msg/EpisodeSummary"]
    obs_topics = [n for n, t in summary.topics.items() if t.type in OBSERVATION_TYPES]
    episodes = {"source": None, "episodes": 0, "steps": 0, "successes": 0, "success_rate": None,
                "mean_return": None, "aborted": 0, "episodes_seen": 0}
    grouping = EpisodeGrouping(path, on_damage="ignore", topics=summary_topics + obs_topics)
    ends: dict[tuple, tuple] = {}      # (file, episode) -> (steps, success, return, aborted) per EpisodeSummary
    obs_ends: dict[tuple, tuple] = {}  # the same from terminal observations, for a bag without summaries
    seen = obs_steps = 0
    for ep in grouping:
        key = (ep.source, ep.episode)
        if ep.summary is not None:
            s = ep.summary
            ends[key] = (s.steps, bool(s.success), float(s.episode_return), bool(s.aborted))
        if ep.observations:
            seen += 1
            obs_steps += sum(step > 0 for step in ep.observations)
            if ep.done_step is not None:
                o = ep.observations[ep.done_step]
                obs_ends[key] = (o.step, bool(o.success), float(o.episode_return), False)
    for file, s in grouping.late_summaries:  # a summary that reached the recorder episodes late still counts
        ends.setdefault((file, int(s.episode)), (s.steps, bool(s.success), float(s.episode_return), bool(s.aborted)))
    source = ends if ends else obs_ends
    if ends:
        episodes["source"] = "episode_summary"
    elif obs_topics:
        episodes["source"] = "observation"
    # Aborted episodes (a timeout, a shutdown) are counted apart: they neither succeed nor fail.
    finished = [v for v in source.values() if not v[3]]
    episodes["aborted"] = len(source) - len(finished)
    if finished:
        episodes["episodes"] = len(finished)
        episodes["steps"] = int(sum(v[0] for v in finished))
        episodes["successes"] = int(sum(v[1] for v in finished))
        episodes["success_rate"] = episodes["successes"] / len(finished)
        episodes["mean_return"] = sum(v[2] for v in finished) / len(finished)
    episodes["episodes_seen"] = seen if seen else len(source)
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
        "warnings": summary.problems + [p for p in grouping.problems
                                        if not any(q.split(": ", 1)[0] == p.split(": ", 1)[0]
                                                   for q in summary.problems)],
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
            f"episodes:    {report['episodes']} finished"
            + (f", {report['aborted']} aborted" if report["aborted"] else "")
            + f" ({report['episodes_seen']} seen), steps {report['steps']}, success "
            f"{report['successes']}/{report['episodes']}"
            + (f" = {100 * rate:.1f} %" if rate is not None else "")
            + (f", mean return {report['mean_return']:.2f}" if report["mean_return"] is not None else "")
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


def repair_bag(path: str | os.PathLike, output: str | os.PathLike | None = None) -> dict:
    """Rewrite the readable messages of a (killed or truncated) bag as a complete bag, so that tools which
    need an indexed file (rosbags, ros2 bag) read it. Writes to `output` (a new bag directory), or by default
    in place: the damaged file is kept beside as <file>.damaged. Returns {'messages', 'problems', 'path'}."""
    src = Path(path)
    summary = inspect_bag(src)
    custom = dict((summary.metadata or {}).get("custom_data") or {})
    custom.pop(CUSTOM_COMPLETE, None)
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
