"""Replay a bag: republish its messages with the QoS their publishers offered and their recorded timing.

    hcrl replay BAG [--rate X | --fast] [--loop] [--clock [HZ]] [--topics T ...] [--namespace NS]
                    [--wait-subscribers N]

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
  for the others (a node's endpoints are discovered together); topics left without are reported. When all
  have them it waits MATCH_SETTLE_S more, for the readers to match the replay's writers in turn.
- --loop plays the bag again from its start, until Ctrl-C (as `ros2 bag play --loop`); SIGINT / SIGTERM end
  any replay after the message being published.
- --clock [HZ] publishes the playback's recorded time on /clock (PlaybackClock), as `ros2 bag play --clock
  [HZ]` does (40 Hz when no HZ is given), so nodes with use_sim_time follow the bag's time.
- --namespace NS moves the topics from the recorded namespace (the recorder's, kept in the bag) to NS.
- The bag may be damaged (killed recorder): its readable messages are replayed, with a warning.
"""
from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass

from hcrl_ros.bags import BagReader, inspect_bag
from hcrl_ros.processes import StopSignals
from hcrl_ros.ros.qos import qos_profile_from_dict

_COMPAT_KEYS = ("reliability", "durability", "deadline", "liveliness", "liveliness_lease_duration")
DEFAULT_CLOCK_HZ = 40.0  # `ros2 bag play --clock` without a value
# A writer counts a reader as matched before the reader has matched the writer (each side discovers the other):
# samples sent in between reach it only with the writer's next heartbeat, up to 3 s later (docs/design.md §6), and
# a recorder then stamps them late. Once every topic has its subscribers, the replay waits this long first.
MATCH_SETTLE_S = 0.5


class PlaybackClock:
    """/clock at `hz` for a replay, as rosbag2's player publishes it (`ros2 bag play --clock HZ`): a
    rosgraph_msgs/Clock on the absolute /clock with the clock QoS (best effort, volatile, keep_last 1), from
    a wall-clock timer, carrying the playback's recorded time (the bag's log times): at the recorded timing,
    the pass's first log time plus the wall time since it x rate, set back to it at each --loop pass (the
    player's clock jumps to the start); with --fast, the log time of the message last published. Between
    the end of a pass and the next it holds the last message's log time. Published from a thread of its
    own, from the first message on (nothing before playback starts)."""

    def __init__(self, node, hz: float):
        from rosgraph_msgs.msg import Clock

        from hcrl_ros.ros.qos import CLOCK_QOS, CLOCK_TOPIC

        self._publisher = node.create_publisher(Clock, CLOCK_TOPIC, CLOCK_QOS)
        self._msg = Clock()
        self._period = 1.0 / hz
        self._origin = (0, 0.0, None)  # (recorded ns, monotonic s, rate or None: the time stands still)
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="replay_clock", daemon=True)
        self.published = 0

    def set(self, recorded_ns: int, rate: float | None = None) -> None:
        """From now on the clock reads `recorded_ns`, advancing at `rate` x the wall time (None: stays)."""
        self._origin = (recorded_ns, time.monotonic(), rate)  # one assignment: the thread reads it whole
        if not self._thread.is_alive() and not self._done.is_set():
            self._thread.start()

    def now_ns(self) -> int:
        recorded, since, rate = self._origin
        return recorded if rate is None else recorded + int((time.monotonic() - since) * rate * 1e9)

    def _run(self) -> None:
        from rclpy._rclpy_pybind11 import RCLError

        tick = time.monotonic()
        while not self._done.is_set():
            self._msg.clock.sec, self._msg.clock.nanosec = divmod(self.now_ns(), 10**9)
            try:
                self._publisher.publish(self._msg)
                self.published += 1
            except RCLError:  # best effort: a tick lost is replaced by the next one
                pass
            tick += self._period
            late = time.monotonic() - tick
            if late > 0:  # a loaded machine: skip the ticks missed, as an rcl timer does, instead of a burst
                tick += math.ceil(late / self._period) * self._period
            self._done.wait(max(0.0, tick - time.monotonic()))

    def stop(self) -> None:
        self._done.set()
        if self._thread.is_alive():
            self._thread.join(5.0)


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


@dataclass
class _Outlet:
    """One replayed topic: its publisher, the name it goes out under, and how --fast paces it."""
    publisher: object
    target: str
    reliable: bool
    window: int  # --fast: messages between acknowledgement waits
    published: int = 0
    unacked: int = 0


def _create_outlets(node, chosen: dict, old_ns: str | None, namespace: str | None, fast: bool, window: int,
                    log) -> dict[str, _Outlet]:
    """A publisher for each chosen topic, under its name in `namespace`, with the QoS adapted from the offers."""
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from hcrl_ros.ros import qos as Q
    from hcrl_ros.ros.recorder_node import message_class

    table_depth = {name.rsplit('/', 1)[-1]: profile.depth for name, (_, profile) in Q.RECORDED_TOPICS.items()}
    outlets = {}
    for name, info in chosen.items():
        target = remap_topic(name, old_ns, namespace)
        depth = table_depth.get(name.rsplit("/", 1)[-1], 10)
        profile = adapted_qos(info.offered_qos_profiles, depth)
        if fast and profile.durability != DurabilityPolicy.TRANSIENT_LOCAL:
            profile.depth = window  # (a latched topic keeps its depth: that is what late joiners get)
        # A keep_last(d) writer overwrites unacknowledged samples: never more than d in flight. Waiting
        # exactly when the history is full is also what makes Fast DDS send its heartbeat at once.
        outlets[name] = _Outlet(publisher=node.create_publisher(message_class(info.type), target, profile),
                                target=target, reliable=profile.reliability == ReliabilityPolicy.RELIABLE,
                                window=max(1, profile.depth))
        log(f"replay: {name} -> {target} ({info.type}, {info.message_count} msgs, "
            f"{Q.qos_summary(profile)})")
    return outlets


def _wait_for_subscribers(outlets: dict[str, _Outlet], wait_subscribers: int, wait_timeout: float, stop,
                          log) -> list[str]:
    """Wait until every outlet has `wait_subscribers` subscriptions (see the module's docstring); returns the
    topics left without."""
    unmatched = []
    if wait_subscribers > 0 and outlets:
        deadline = time.monotonic() + wait_timeout
        graced = False
        while True:
            missing = [n for n, o in outlets.items() if o.publisher.get_subscription_count() < wait_subscribers]
            if not missing or stop.is_set():
                break
            now = time.monotonic()
            if not graced and len(missing) < len(outlets):
                graced = True
                deadline = min(deadline, now + 1.0)
            if now >= deadline:
                unmatched = [outlets[n].target for n in missing]
                log(f"replay: warning: fewer than {wait_subscribers} subscriber(s) on {unmatched}; "
                    "going on")
                break
            time.sleep(0.01)
        if not unmatched:
            stop.wait(MATCH_SETTLE_S)
    return unmatched


class _Player:
    """Plays passes of a bag over the outlets, at the recorded timing x rate or --fast, and counts what the
    result of replay() reports."""

    def __init__(self, outlets: dict[str, _Outlet], clock: PlaybackClock | None, *, rate: float, fast: bool,
                 ack_timeout: float, stop):
        from rclpy.duration import Duration

        self.outlets, self.clock, self.rate, self.fast, self.stop = outlets, clock, rate, fast, stop
        self.ack_timeout = Duration(seconds=ack_timeout)
        self.failures = 0
        self.max_lag = 0.0
        self.slow_acks = 0
        self.started = None
        self.passes = 0
        self.problems = []

    def play_pass(self, reader) -> bool:
        """Publish what `reader` reads until its end or `stop`; False when it had no message for an outlet."""
        first_log = t0 = None
        for m in reader:
            outlet = self.outlets.get(m.topic)
            if outlet is None:
                continue
            if first_log is None:  # each pass is timed from its first message
                first_log, t0 = m.log_time, time.monotonic()
                self.started = self.started or t0
                if self.clock is not None:
                    self.clock.set(first_log, None if self.fast else self.rate)
            if not self.fast:
                self._wait_until(t0 + (m.log_time - first_log) / 1e9 / self.rate)
            if self.stop.is_set():
                break
            self._publish(outlet, m.data)
            if self.clock is not None and self.fast:
                self.clock.set(m.log_time)
            last_log = m.log_time
            if self.fast and outlet.reliable:
                self._wait_for_full_window(outlet)
        else:
            self.passes += first_log is not None
            if self.clock is not None and first_log is not None:
                self.clock.set(last_log)  # the bag's time ends here, while the next pass opens
        self.problems += [p for p in reader.problems if p not in self.problems]
        return first_log is not None

    def _wait_until(self, due: float) -> None:
        wait = due - time.monotonic()
        if wait > 0:
            self.stop.wait(wait)
        else:
            self.max_lag = max(self.max_lag, -wait)

    def _publish(self, outlet: _Outlet, data) -> None:
        from rclpy._rclpy_pybind11 import RCLError

        give_up = time.monotonic() + 5.0
        while True:
            try:
                outlet.publisher.publish(data)
                outlet.published += 1
                return
            except RCLError:
                if time.monotonic() > give_up:
                    self.failures += 1
                    return
                time.sleep(0.001)

    def _wait_for_full_window(self, outlet: _Outlet) -> None:
        outlet.unacked += 1
        if outlet.unacked >= outlet.window:
            outlet.unacked = 0
            if not outlet.publisher.wait_for_all_acked(self.ack_timeout):
                self.slow_acks += 1

    def wait_for_last_acks(self) -> None:
        """The last messages reach the readers before we go."""
        for outlet in self.outlets.values():
            if outlet.reliable and not outlet.publisher.wait_for_all_acked(self.ack_timeout):
                self.slow_acks += 1


def replay(bag: str, *, rate: float = 1.0, fast: bool = False, loop: bool = False, clock_hz: float = 0.0,
           topics: list[str] | None = None, namespace: str | None = None, wait_subscribers: int = 1,
           wait_timeout: float = 10.0, window: int = 50, ack_timeout: float = 5.0, stop=None, context=None,
           log=None) -> dict:
    """Republish `bag` (a bag directory or .mcap), once or, with `loop`, again and again until `stop` (a
    threading.Event, or StopSignals) is set; `stop` also ends a single pass early. clock_hz > 0: /clock at
    that rate (PlaybackClock). Needs an initialised rclpy context (default: the global one). Returns
    {'published': {topic: n}, 'seconds', 'passes', 'interrupted', 'clock_messages', 'unmatched': [...],
    'problems': [...], ...}.

    Acknowledgements (Fast DDS, measured here): a reliable writer asks for acknowledgements with a
    heartbeat every 3 s, or at once when its keep_last history is full (and, in ASYNCHRONOUS publication
    mode, mostly with the data). So --fast gives each volatile topic a history of exactly `window` and waits
    when it is full (~6 ms a wait; 20,000 Observations to the recorder in 2.6 s, none lost), and main()
    sets RMW_FASTRTPS_PUBLICATION_MODE=ASYNCHRONOUS unless it is set. The final wait, for the last
    partial window, can still take up to the 3 s heartbeat period."""
    from rclpy.node import Node

    from hcrl_ros.ros import qos as Q

    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    if not fast and not rate > 0:
        raise ValueError("rate must be > 0")
    if clock_hz < 0:
        raise ValueError("clock_hz must be > 0 (or 0: no /clock)")
    stop = stop if stop is not None else threading.Event()
    summary = inspect_bag(bag)
    for problem in summary.problems:
        log(f"replay: warning: {problem}")
    old_ns = summary.namespace
    chosen = {name: info for name, info in summary.topics.items() if _selected(name, old_ns, topics)}
    if topics and not chosen:
        raise SystemExit(f"replay: none of {topics} in the bag (topics: {sorted(summary.topics)})")
    node_ns = _normalise_ns(namespace) if namespace else (old_ns or "/")
    node = Node("replay", namespace=node_ns, context=context)
    clock = None
    try:
        outlets = _create_outlets(node, chosen, old_ns, namespace, fast, window, log)
        if clock_hz > 0:
            clock = PlaybackClock(node, clock_hz)
            log(f"replay: {Q.CLOCK_TOPIC} at {clock_hz:g} Hz ({Q.qos_summary(Q.CLOCK_QOS)})")
        wait_started = time.monotonic()
        unmatched = _wait_for_subscribers(outlets, wait_subscribers, wait_timeout, stop, log)
        waited = time.monotonic() - wait_started

        player = _Player(outlets, clock, rate=rate, fast=fast, ack_timeout=ack_timeout, stop=stop)
        files = BagReader(bag).files  # (found once: a pass that reads metadata.yaml again starts later)
        while not stop.is_set():
            played = player.play_pass(BagReader(files, topics=list(chosen), decode=False, on_damage="ignore"))
            if not loop or not played:
                break
        interrupted = stop.is_set()
        if clock is not None:
            clock.stop()
        seconds = (time.monotonic() - player.started) if player.started is not None else 0.0
        acked_started = time.monotonic()
        if not interrupted:  # (Ctrl-C: go at once)
            player.wait_for_last_acks()
        final_ack = time.monotonic() - acked_started
        for problem in player.problems:
            log(f"replay: warning: {problem}")
        published = {name: outlet.published for name, outlet in outlets.items()}
        return {
            "bag": str(bag), "published": {outlets[n].target: c for n, c in published.items()},
            "messages": sum(published.values()), "seconds": seconds, "waited_for_subscribers_s": waited,
            "recorded_seconds": summary.duration_ns / 1e9, "rate": None if fast else rate, "fast": fast,
            "loop": loop, "passes": player.passes, "interrupted": interrupted,
            "clock_hz": clock_hz or None, "clock_messages": clock.published if clock is not None else 0,
            "max_lag_s": player.max_lag, "publish_failures": player.failures, "ack_timeouts": player.slow_acks,
            "final_ack_s": final_ack, "unmatched": unmatched,
            "problems": summary.problems + [p for p in player.problems if p not in summary.problems],
        }
    finally:
        if clock is not None:
            clock.stop()
        node.destroy_node()


def _positive_float(text: str) -> float:
    import argparse

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def add_arguments(parser) -> None:
    parser.add_argument("bag", help="bag directory or .mcap file")
    speed = parser.add_mutually_exclusive_group()
    speed.add_argument("--rate", type=float, default=1.0, help="speed factor on the recorded timing (default 1)")
    speed.add_argument("--fast", action="store_true",
                       help="as fast as the subscribers take it (acknowledged every --window messages)")
    parser.add_argument("--loop", action="store_true", help="play the bag again from its start until Ctrl-C")
    parser.add_argument("--clock", type=_positive_float, nargs="?", const=DEFAULT_CLOCK_HZ, default=0.0,
                        metavar="HZ", help="publish the recorded time on /clock at HZ (default "
                                           f"{DEFAULT_CLOCK_HZ:g} when HZ is left out), as ros2 bag play --clock")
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
    from rclpy.signals import SignalHandlerOptions

    # Our handlers (not rclpy's, which would shut the context down under the publishers): Ctrl-C ends the
    # replay after the message being published, and the result is still printed.
    stop = StopSignals().install()
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    try:
        result = replay(args.bag, rate=args.rate, fast=args.fast, loop=args.loop, clock_hz=args.clock,
                        topics=args.topics, namespace=args.namespace, wait_subscribers=args.wait_subscribers,
                        wait_timeout=args.wait_timeout, window=args.window, stop=stop)
    finally:
        if rclpy.ok():
            rclpy.shutdown()
        stop.restore()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        rate = result["messages"] / result["seconds"] if result["seconds"] > 0 else 0.0
        print(f"replayed {result['messages']} messages in {result['seconds']:.3f} s ({rate:.0f} msg/s; recorded "
              f"span {result['recorded_seconds']:.3f} s"
              + (f", {result['publish_failures']} publish failures" if result["publish_failures"] else "")
              + f"; waited {result['waited_for_subscribers_s']:.2f} s for subscribers)"
              + (f"; {result['passes']} whole passes" if args.loop else "")
              + (f"; {result['clock_messages']} /clock messages at {args.clock:g} Hz" if args.clock else "")
              + ("; interrupted" if result["interrupted"] else ""))
        for topic, n in sorted(result["published"].items()):
            print(f"  {topic}: {n}")
    if result["publish_failures"]:
        return 1
    # Ctrl-C is how a looped replay ends; a single pass cut short says so.
    return 130 if result["interrupted"] and not args.loop else 0


if __name__ == "__main__":  # python -m hcrl_ros.ros.replay BAG ...
    import argparse

    _parser = argparse.ArgumentParser(prog="replay", description=__doc__.splitlines()[0])
    add_arguments(_parser)
    sys.exit(main(_parser.parse_args()))
