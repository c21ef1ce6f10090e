"""QoS profiles, topic names and discovery helpers shared by every hcrl_ros node (and the tests).

QoS choices (all explicit, none left to the rmw's defaults):

ROUND_QOS     reliable, volatile, keep_last 100 -- the lock-step round topics (observation, termination,
              subtask, action). One message per topic is in flight per round, so the depth only absorbs
              bursts (e.g. a replay running faster than real time) without blocking the publisher, which
              KEEP_ALL would (docs/design.md §2). Volatile: a late joiner must not act on old rounds.
LATCHED_QOS   reliable, transient_local, keep_last 1 -- the episode's instruction list: published once per
              episode, and a controller that starts (or restarts) mid-episode still receives the current one.
LATCHED_READER_QOS  reliable, transient_local, keep_all -- how the meta controller reads `instructions`:
              anyone can publish there, and a keep_last reader overwrites what its callback has not taken
              yet (docs/design.md §6), so a burst of other publishers' lists could push out the env's.
latched_qos(depth)  LATCHED_QOS with keep_last `depth`: the batched env's instruction lists (batch B: depth B, so
              that the B lists of a first round, or of a round in which every row starts an episode, all reach
              a reader that matched after they were published; docs/design.md §2, "Batched rounds").
SUMMARY_QOS   reliable, transient_local, keep_last 100 -- episode summaries: a monitor or recorder that joins
              late still gets the last 100 episodes; a volatile subscriber (e.g. `ros2 topic echo`) simply
              gets new ones (transient_local publisher + volatile subscriber is compatible, the reverse not).
CLOCK_QOS     best effort, volatile, keep_last 1 -- `/clock` from `hcrl replay --clock`, as rosbag2 offers it.

ACTION_FEEDBACK_QOS  reliable, volatile, keep_last 100 -- the execute_instructions action's feedback (one
              message per step, so the depth of the round topics); its services and status topic keep
              rclpy's standard action profiles, which every action client (`ros2 action`) expects.

VIEW_QOS      reliable, volatile, keep_last 5 -- the rendered picture (view/image, sensor_msgs/Image). Reliable,
              because a reliable publisher matches every subscriber: reliable ones (image_transport's default,
              so rqt_image_view; the recorder) and best-effort ones (`ros2 topic hz`'s sensor-data profile;
              Foxglove adapts to the publisher), while a best-effort publisher would not match the former.
              A 1.4 MB frame travels in many fragments, and best effort loses the frame with any one of them.
              keep_last 5: a slow viewer never holds the env up (it misses frames; the recorder, a frame or
              two behind at most, misses none). Volatile: a late joiner waits for the next frame, as with a
              camera.

CAMERA_QOS    reliable, volatile, keep_last 100 -- the 3D world's first-person image (camera/image_raw,
              sensor_msgs/Image, 12 KiB), one per observation. Reliable for the reason of VIEW_QOS (it matches
              `ros2 topic hz`'s best-effort subscription and reliable ones alike); the round topics' depth, so
              the recorder, which keeps up with the observations, records every image.

A subscriber must ask for no more than the publisher offers: transient_local subscriptions only match
transient_local publishers, so subscribe to `instructions` with LATCHED_QOS.

Nothing here but spin_until needs a running executor: DDS matches endpoints in its own threads, so waiting
for matches works from a plain loop, before spinning starts.
"""
from __future__ import annotations

import time
from typing import Callable

from rclpy._rclpy_pybind11 import RCLError
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy

from hcrl_ros.bags.format import INFINITE_DURATION, duration_dict

ROUND_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
)
LATCHED_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
)


def latched_qos(depth: int) -> QoSProfile:
    """LATCHED_QOS `depth` deep (the env's instruction lists at batch `depth`; depth 1 is LATCHED_QOS)."""
    return QoSProfile(reliability=LATCHED_QOS.reliability, durability=LATCHED_QOS.durability,
                      history=LATCHED_QOS.history, depth=depth)


LATCHED_READER_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_ALL,
)
SUMMARY_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
)
ACTION_FEEDBACK_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
)

# /clock as `ros2 bag play --clock` offers it (rclcpp::ClockQoS: the sensor-data profile with depth 1) and
# rclpy's TimeSource subscribes to it. An absolute name: it stays /clock in any namespace.
CLOCK_TOPIC = "/clock"
CLOCK_QOS = QoSProfile(
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
)

VIEW_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=5,
)
CAMERA_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
)

# Topic names (docs/design.md §2), their message types and QoS: one place for nodes, recorder and replay.
# Relative names: a node resolves them in its namespace (default /hcrl, `-r __ns:=/other` moves the whole
# system), e.g. node.resolve_topic_name(OBSERVATION_TOPIC) == "/hcrl/observation". A tool that is not one of
# the system's nodes (recorder, replay, tests) resolves them the same way, with its node in that namespace.
DEFAULT_NAMESPACE = "/hcrl"
OBSERVATION_TOPIC = "observation"
INSTRUCTIONS_TOPIC = "instructions"
TERMINATION_TOPIC = "termination"
SUBTASK_TOPIC = "subtask"
ACTION_TOPIC = "action"
EPISODE_SUMMARY_TOPIC = "episode_summary"
VIEW_IMAGE_TOPIC = "view/image"
# The batched rounds (the env's batch > 1): one message per round carrying B episodes' messages.
OBSERVATION_BATCH_TOPIC = "observation_batch"
TERMINATION_BATCH_TOPIC = "termination_batch"
SUBTASK_BATCH_TOPIC = "subtask_batch"
ACTION_BATCH_TOPIC = "action_batch"
CAMERA_IMAGE_TOPIC = "camera/image_raw"  # the 3D world's first-person image, as a camera driver names it
# The env node's action (hcrl_msgs/action/ExecuteInstructions): give the agent a task (docs/design.md §2).
EXECUTE_INSTRUCTIONS_ACTION = "execute_instructions"

# topic -> (full message type name, QoS profile)
TOPICS: dict[str, tuple[str, QoSProfile]] = {
    OBSERVATION_TOPIC: ("hcrl_msgs/msg/Observation", ROUND_QOS),
    INSTRUCTIONS_TOPIC: ("hcrl_msgs/msg/InstructionList", LATCHED_QOS),
    TERMINATION_TOPIC: ("hcrl_msgs/msg/Termination", ROUND_QOS),
    SUBTASK_TOPIC: ("hcrl_msgs/msg/SubtaskArguments", ROUND_QOS),
    ACTION_TOPIC: ("hcrl_msgs/msg/Action", ROUND_QOS),
    EPISODE_SUMMARY_TOPIC: ("hcrl_msgs/msg/EpisodeSummary", SUMMARY_QOS),
}
# The batched rounds: each element is the single protocol's message; instruction lists and summaries stay on
# `instructions` and `episode_summary`. The round QoS: a message per round, as the single protocol's.
BATCH_TOPICS: dict[str, tuple[str, QoSProfile]] = {
    OBSERVATION_BATCH_TOPIC: ("hcrl_msgs/msg/ObservationBatch", ROUND_QOS),
    TERMINATION_BATCH_TOPIC: ("hcrl_msgs/msg/TerminationBatch", ROUND_QOS),
    SUBTASK_BATCH_TOPIC: ("hcrl_msgs/msg/SubtaskArgumentsBatch", ROUND_QOS),
    ACTION_BATCH_TOPIC: ("hcrl_msgs/msg/ActionBatch", ROUND_QOS),
}
# Views of the world for people (not part of the controllers' protocol): the env node's rendered picture.
VIEW_TOPICS: dict[str, tuple[str, QoSProfile]] = {
    VIEW_IMAGE_TOPIC: ("sensor_msgs/msg/Image", VIEW_QOS),
}
# The 3D world's first-person image of every observation (the Observation's `camera`), for image tools.
CAMERA_TOPICS: dict[str, tuple[str, QoSProfile]] = {
    CAMERA_IMAGE_TOPIC: ("sensor_msgs/msg/Image", CAMERA_QOS),
}
# What the recorder records and replay republishes.
RECORDED_TOPICS: dict[str, tuple[str, QoSProfile]] = {**TOPICS, **BATCH_TOPICS, **VIEW_TOPICS, **CAMERA_TOPICS}


def resolve_topic(topic: str, namespace: str = DEFAULT_NAMESPACE) -> str:
    """Absolute name of a relative topic in `namespace`: resolve_topic("observation") == "/hcrl/observation"."""
    if topic.startswith("/"):
        return topic
    namespace = "/" + namespace.strip("/")
    return (namespace.rstrip("/") + "/" + topic) if namespace != "/" else "/" + topic


def wait_until(predicate: Callable[[], bool], timeout: float, poll: float = 0.005) -> bool:
    """Poll `predicate` until it is true (returns True) or `timeout` seconds pass (returns False)."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll)


def wait_for_subscribers(publisher, count: int = 1, timeout: float = 10.0, poll: float = 0.005) -> bool:
    """Wait until `publisher` has matched at least `count` subscriptions; False on timeout.

    Messages published before a subscription has matched are lost (docs/design.md §6): call this before
    the first message of a round. Discovery of a new node took ~2 s on a loaded machine; allow for it.
    """
    return wait_until(lambda: publisher.get_subscription_count() >= count, timeout, poll)


def wait_for_publishers(subscription, count: int = 1, timeout: float = 10.0, poll: float = 0.005) -> bool:
    """Wait until `subscription` has matched at least `count` publishers; False on timeout."""
    return wait_until(lambda: subscription.get_publisher_count() >= count, timeout, poll)


def spin_until(executor, predicate: Callable[[], bool], timeout: float, step: float = 0.05) -> bool:
    """executor.spin_once(step) until `predicate()` is true (True) or `timeout` s pass (False).

    Works with SingleThreadedExecutor and EventsExecutor alike (never call EventsExecutor.spin(): it does
    not return after shutdown in rclpy 7.1.6, docs/design.md §6)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() >= deadline:
            return False
        executor.spin_once(timeout_sec=step)
    return True


def publish_with_retry(publisher, msg, attempts: int = 5, backoff: float = 0.002) -> None:
    """publisher.publish(msg), retrying a few times on RCLError ("Failed to publish" seen on an overloaded
    machine, docs/design.md §6) with a growing pause; re-raises the last error."""
    for attempt in range(attempts):
        try:
            publisher.publish(msg)
            return
        except RCLError:
            if attempt == attempts - 1:
                raise
            time.sleep(backoff * (2 ** attempt))


def qos_summary(profile: QoSProfile) -> str:
    """'reliable/transient_local/keep_last(1)': a short human-readable form for logs."""
    history = profile.history.name.lower()
    if profile.history == HistoryPolicy.KEEP_LAST:
        history += f"({profile.depth})"
    return f"{profile.reliability.name.lower()}/{profile.durability.name.lower()}/{history}"


__all__ = [
    "ROUND_QOS", "LATCHED_QOS", "SUMMARY_QOS", "VIEW_QOS", "CAMERA_QOS", "CLOCK_QOS", "CLOCK_TOPIC", "TOPICS",
    "VIEW_TOPICS", "CAMERA_TOPICS", "CAMERA_IMAGE_TOPIC",
    "RECORDED_TOPICS", "DEFAULT_NAMESPACE", "resolve_topic", "OBSERVATION_TOPIC", "INSTRUCTIONS_TOPIC",
    "TERMINATION_TOPIC", "SUBTASK_TOPIC", "ACTION_TOPIC", "EPISODE_SUMMARY_TOPIC", "VIEW_IMAGE_TOPIC", "wait_until",
    "wait_for_subscribers", "wait_for_publishers", "spin_until", "publish_with_retry", "qos_summary",
    "ACTION_FEEDBACK_QOS", "EXECUTE_INSTRUCTIONS_ACTION", "BATCH_TOPICS", "OBSERVATION_BATCH_TOPIC",
    "TERMINATION_BATCH_TOPIC", "SUBTASK_BATCH_TOPIC", "ACTION_BATCH_TOPIC", "latched_qos",
]


def qos_profile_from_dict(d: dict, default_depth: int = 10):
    """A recorded (rosbag2 v9) QoS dict -> the QoSProfile of a publisher that offers what was recorded.
    A recorded 'unknown' history (what discovery reports) becomes keep_last(default_depth), as rosbag2's
    playback does; infinite durations stay the rmw default."""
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
        dur = duration_dict(d.get(key, INFINITE_DURATION))
        if dur != INFINITE_DURATION and (dur["sec"] or dur["nsec"]):
            kwargs[key] = Duration(seconds=dur["sec"], nanoseconds=dur["nsec"])
    return QoSProfile(**kwargs)
