"""Replay a bag: republish its messages with the QoS their publishers offered and their recorded timing.

    hcrl replay BAG [--rate X | --fast] [--topics T ...] [--namespace NS] [--wait-subscribers N]

- QoS: from each topic's recorded offered_qos_profiles (channel metadata, else metadata.yaml), adapted as
  rosbag2's playback does: when all recorded publishers offered the same compatibility policies, offer
  those (reliability, durability, deadline, liveliness); otherwise the default reliable/volatile. The
  history depth, which discovery does not report, is the hcrl topic's own (qos.RECORDED_TOPICS) or 10.
- Timing: a message is published when (its log time - the first one's) / rate has passed. --fast publishes
  as fast as the subscribers take it: every `window` messages of a topic it waits until the reliable
  readers have acknowledged them (so a keep_last reader of depth >= window loses nothing). Acknowledged means
  "in the reader's history", not "taken by its callback": a keep_last(1) reader (the latched instruction
  list) whose callback is slower than the replay keeps only the latest message, which is what latching is.
- Before the first message it waits until every publisher has matched N subscriptions (--wait-subscribers,
  default 1; 0 = do not wait), at most --wait-timeout seconds, and once one topic has them, one more second
  for the others (a node's endpoints are discovered together); topics left without are reported.
- --namespace NS moves the topics from the recorded namespace (the recorder's, kept in the bag) to NS.
- The bag may be damaged (killed recorder): its readable messages are replayed, with a warning.
"""
from __future__ import annotations

import sys
import time

from hcrl_ros.bags import BagReader, inspect_bag
from hcrl_ros.ros.qos import qos_profile_from_dict

_COMPAT_KEYS = ("reliability", "durability", "deadline", "liveliness", "liveliness_lease_duration")


def adapted_qos(profiles: list[dict], default_depth: int):
    """The QoSProfile to offer for a topic recorded with `profiles` (rosbag2's adapt_offer_to_recorded_offers)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy, DurabilityPolicy, HistoryPolicy

    if profiles and all(all(p.get(k) == profiles[0].get(k) for k in _COMPAT_KEYS) for p in profiles):
        first = dict(profiles[0])
        if first.get("history") not in ("keep_last", "keep_all") or int(first.get("depth", 0)) <= 0:
            first["history"], first["depth"] = "keep_last", default_depth
        return qos_profile_from_dict(first, default_depth)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=default_depth,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def _normalise_ns(ns: str) -> str:
    ns = "/" + ns.strip("/")
    return ns


def remap_topic(topic: str, old_ns: str | None, new_ns: str | None) -> str:
    """'/hcrl/observation' from namespace '/hcrl' to '/other' -> '/other/observation' (others unchanged)."""
    if new_ns is None or old_ns is None:
        return topic
    old_ns, new_ns = _normalise_ns(old_ns), _normalise_ns(new_ns)
    prefix = old_ns.rstrip("/") + "/"
    if old_ns == "/":
        return new_ns.rstrip("/") + topic
    if topic.startswith(prefix):
        return new_ns.rstrip("/") + "/" + topic[len(prefix):]
    return topic


def _selected(topic: str, old_ns: str | None, wanted: list[str] | None) -> bool:
    if not wanted:
        return True
    rel = topic[len(old_ns.rstrip("/")) + 1:] if old_ns and topic.startswith(old_ns.rstrip("/") + "/") else None
    return any(w in (topic, rel, topic.rsplit("/", 1)[-1]) for w in wanted)


def replay(bag: str, *, rate: float = 1.0, fast: bool = False, topics: list[str] | None = None,
           namespace: str | None = None, wait_subscribers: int = 1, wait_timeout: float = 10.0,
           window: int = 50, ack_timeout: float = 5.0, context=None, log=None) -> dict:
    """Republish `bag` (a bag directory or .mcap). Needs an initialised rclpy context (default: the global
    one). Returns {'published': {topic: n}, 'seconds', 'unmatched': [...], 'problems': [...], ...}.

    Acknowledgements (Fast DDS, measured here): a reliable writer asks for acknowledgements with a
    heartbeat every 3 s, or at once when its keep_last history is full (and, in ASYNCHRONOUS publication
    mode, mostly with the data). So --fast gives each volatile topic a history of exactly `window` and waits
    when it is full (~6 ms a wait; 20,000 Observations to the recorder in 2.6 s, none lost), and main()
    sets RMW_FASTRTPS_PUBLICATION_MODE=ASYNCHRONOUS unless it is set. The final wait, for the last
    partial window, can still take up to the 3 s heartbeat period."""
    from rclpy.duration import Duration
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    from rclpy._rclpy_pybind11 import RCLError

    from hcrl_ros.ros import qos as Q
    from hcrl_ros.ros.recorder_node import message_class

    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    if not fast and not rate > 0:
        raise ValueError("rate must be > 0")
    summary = inspect_bag(bag)
    for problem in summary.problems:
        log(f"replay: warning: {problem}")
    old_ns = summary.namespace
    chosen = {name: info for name, info in summary.topics.items() if _selected(name, old_ns, topics)}
    if topics and not chosen:
        raise SystemExit(f"replay: none of {topics} in the bag (topics: {sorted(summary.topics)})")
    node_ns = _normalise_ns(namespace) if namespace else (old_ns or "/")
    node = Node("replay", namespace=node_ns, context=context)
    table_depth = {name.rsplit('/', 1)[-1]: profile.depth for name, (_, profile) in Q.RECORDED_TOPICS.items()}
    publishers, remapped, reliable, windows = {}, {}, {}, {}
    try:
        for name, info in chosen.items():
            target = remap_topic(name, old_ns, namespace)
            depth = table_depth.get(name.rsplit("/", 1)[-1], 10)
            profile = adapted_qos(info.offered_qos_profiles, depth)
            if fast and profile.durability != DurabilityPolicy.TRANSIENT_LOCAL:
                profile.depth = window  # (a latched topic keeps its depth: that is what late joiners get)
            # A keep_last(d) writer overwrites unacknowledged samples: never more than d in flight. Waiting
            # exactly when the history is full is also what makes Fast DDS send its heartbeat at once.
            windows[name] = max(1, profile.depth)
            publishers[name] = node.create_publisher(message_class(info.type), target, profile)
            remapped[name] = target
            reliable[name] = profile.reliability == ReliabilityPolicy.RELIABLE
            log(f"replay: {name} -> {target} ({info.type}, {info.message_count} msgs, "
                f"{Q.qos_summary(profile)})")

        unmatched = []
        wait_started = time.monotonic()
        if wait_subscribers > 0 and publishers:
            deadline = time.monotonic() + wait_timeout
            graced = False
            while True:
                missing = [n for n, p in publishers.items() if p.get_subscription_count() < wait_subscribers]
                if not missing:
                    break
                now = time.monotonic()
                if not graced and len(missing) < len(publishers):
                    graced = True
                    deadline = min(deadline, now + 1.0)
                if now >= deadline:
                    unmatched = [remapped[n] for n in missing]
                    log(f"replay: warning: fewer than {wait_subscribers} subscriber(s) on {unmatched}; "
                        "going on")
                    break
                time.sleep(0.01)

        waited = time.monotonic() - wait_started
        published = {name: 0 for name in publishers}
        failures = 0
        max_lag = 0.0
        unacked = {name: 0 for name in publishers}
        slow_acks = 0
        first_log = None
        t0 = None
        reader = BagReader(bag, topics=list(chosen), decode=False, on_damage="ignore")
        for m in reader:
            pub = publishers.get(m.topic)
            if pub is None:
                continue
            if first_log is None:
                first_log, t0 = m.log_time, time.monotonic()
            if not fast:
                due = t0 + (m.log_time - first_log) / 1e9 / rate
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                else:
                    max_lag = max(max_lag, -wait)
            give_up = time.monotonic() + 5.0
            while True:
                try:
                    pub.publish(m.data)
                    published[m.topic] += 1
                    break
                except RCLError:
                    if time.monotonic() > give_up:
                        failures += 1
                        break
                    time.sleep(0.001)
            if fast and reliable[m.topic]:
                unacked[m.topic] += 1
                if unacked[m.topic] >= windows[m.topic]:
                    unacked[m.topic] = 0
                    if not pub.wait_for_all_acked(Duration(seconds=ack_timeout)):
                        slow_acks += 1
        seconds = (time.monotonic() - t0) if t0 is not None else 0.0
        acked_started = time.monotonic()
        for name, p in publishers.items():  # the last messages reach the readers before we go
            if reliable[name] and not p.wait_for_all_acked(Duration(seconds=ack_timeout)):
                slow_acks += 1
        final_ack = time.monotonic() - acked_started
        for problem in reader.problems:
            log(f"replay: warning: {problem}")
        result = {
            "bag": str(bag), "published": {remapped[n]: c for n, c in published.items()},
            "messages": sum(published.values()), "seconds": seconds, "waited_for_subscribers_s": waited,
            "recorded_seconds": summary.duration_ns / 1e9, "rate": None if fast else rate, "fast": fast,
            "max_lag_s": max_lag, "publish_failures": failures, "ack_timeouts": slow_acks, "final_ack_s": final_ack, "unmatched": unmatched,
            "problems": summary.problems + [p for p in reader.problems if p not in summary.problems],
        }
        return result
    finally:
        node.destroy_node()


def add_arguments(parser) -> None:
    parser.add_argument("bag", help="bag directory or .mcap file")
    speed = parser.add_mutually_exclusive_group()
    speed.add_argument("--rate", type=float, default=1.0, help="speed factor on the recorded timing (default 1)")
    speed.add_argument("--fast", action="store_true",
                       help="as fast as the subscribers take it (acknowledged every --window messages)")
    parser.add_argument("--topics", nargs="+", default=None, metavar="TOPIC",
                        help="only these topics (full names or relative to the recorded namespace)")
    parser.add_argument("--namespace", default=None, metavar="NS",
                        help="republish under NS instead of the recorded namespace")
    parser.add_argument("--wait-subscribers", type=int, default=1, metavar="N",
                        help="wait for N matched subscriptions per topic first (default 1; 0 = no wait)")
    parser.add_argument("--wait-timeout", type=float, default=10.0, metavar="S",
                        help="longest wait for subscribers (default 10 s)")
    parser.add_argument("--window", type=int, default=50, help="--fast: messages between acknowledgement waits")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def main(args) -> int:
    import json

    import os

    # Fast acknowledgements (see replay()); the env var is read when the DDS participant is created.
    os.environ.setdefault("RMW_FASTRTPS_PUBLICATION_MODE", "ASYNCHRONOUS")
    import rclpy

    rclpy.init()
    try:
        result = replay(args.bag, rate=args.rate, fast=args.fast, topics=args.topics, namespace=args.namespace,
                        wait_subscribers=args.wait_subscribers, wait_timeout=args.wait_timeout,
                        window=args.window)
    finally:
        if rclpy.ok():
            rclpy.shutdown()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        rate = result["messages"] / result["seconds"] if result["seconds"] > 0 else 0.0
        print(f"replayed {result['messages']} messages in {result['seconds']:.3f} s ({rate:.0f} msg/s; recorded "
              f"span {result['recorded_seconds']:.3f} s"
              + (f", {result['publish_failures']} publish failures" if result["publish_failures"] else "")
              + f"; waited {result['waited_for_subscribers_s']:.2f} s for subscribers)")
        for topic, n in sorted(result["published"].items()):
            print(f"  {topic}: {n}")
    return 0 if not result["publish_failures"] else 1


if __name__ == "__main__":  # python -m hcrl_ros.ros.replay BAG ...
    import argparse

    _parser = argparse.ArgumentParser(prog="replay", description=__doc__.splitlines()[0])
    add_arguments(_parser)
    sys.exit(main(_parser.parse_args()))
