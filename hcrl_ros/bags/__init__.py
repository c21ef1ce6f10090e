"""rosbag2-style MCAP bags without ROS: the format, a crash-safe writer, a damage-tolerant streaming reader,
episodes rebuilt from the messages, and the report/repair tools. Used by the recorder and replay nodes
(`hcrl_ros.ros`) and by the offline trainer (`hcrl_ros.training.offline`); nothing here imports rclpy.

    format.py    names, message definitions (ros2msg schema text), QoS dicts, metadata.yaml
    writer.py    BagWriter(path).add_topic(...).write(topic, cdr, log_time) ... .close()
    reader.py    BagReader(paths, topics=, decode=) -> BagMessage in log-time order; .problems
    episodes.py  iter_episodes(paths) -> RecordedEpisode (messages by step); EpisodeReader -> Episode arrays
    report.py    inspect_bag, bag_report (`hcrl bag info`), repair_bag (`hcrl bag repair`)
"""
from .episodes import Episode, EpisodeGrouping, EpisodeReader, EpisodeReport, RecordedEpisode, iter_episodes, read_episodes
from .format import (METADATA_FILE, ROSBAG2_VERSION, BagDamageError, BagDamageWarning, TopicInfo, build_metadata,
                     dump_qos_profiles, header_stamp_ns, message_definition, parse_qos_profiles, qos_to_dict,
                     read_metadata, starts_with_header)
from .reader import BagMessage, BagReader, bag_files, iter_messages
from .report import BagSummary, bag_report, format_report, inspect_bag, repair_bag
from .writer import BagWriter

__all__ = [
    "BagDamageError", "BagDamageWarning", "BagMessage", "BagReader", "BagSummary", "BagWriter", "Episode",
    "EpisodeGrouping", "EpisodeReader", "EpisodeReport", "METADATA_FILE", "ROSBAG2_VERSION", "RecordedEpisode",
    "TopicInfo", "bag_files", "bag_report", "build_metadata", "dump_qos_profiles", "format_report", "header_stamp_ns",
    "inspect_bag", "iter_episodes", "iter_messages", "message_definition", "parse_qos_profiles", "qos_to_dict",
    "read_episodes", "read_metadata", "repair_bag", "starts_with_header",
]
