"""What the three round nodes (env, meta controller, subtask controller) share: ignored-message counts that log
once per kind (hcrl_ros/rounds/keys.py has the round-key protocol), safe publishing, the wait for an episode's
first answers' peers, latency statistics and the main loop.

Main loop. `rclpy.experimental.EventsExecutor.spin()` never returns after shutdown or SIGINT in rclpy 7.1.6
(docs/design.md §6), so `run_node` drives it with `while rclpy.ok(): executor.spin_once(timeout_sec=...)`
and calls the node's `tick()` between events (deadlines, status lines). SIGINT / SIGTERM set a flag (our
handlers, not rclpy's), the loop ends, the node publishes its last messages (`on_stop`: the env's aborted
summary of an episode in flight) and logs its final statistics as one JSON line ('final stats {...}') before
it is destroyed and rclpy is shut down. A message that DDS failed to deliver (a reader's queue full on a
loaded machine) is sent again only on the writer's heartbeat, every 3 s, which is also when acknowledgements
come (Fast DDS, synchronous publication): so only a node whose last messages must arrive waits for them
(`wait_for_acknowledgements`, the env after an interrupted episode's summary); what a reader has received
stays in its history after the writer's process is gone.
"""
from __future__ import annotations

import json
import sys
import time
from collections import defaultdict

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.node import Node

from hcrl_ros.batches import BatchShapeError
from hcrl_ros.ros.params import declare
from hcrl_ros.ros.qos import DEFAULT_NAMESPACE, ROUND_QOS, publish_with_retry, wait_until
from hcrl_ros.rounds.keys import Ignored, LatencyStats

ACK_TIMEOUT = 3.5  # s: one heartbeat period of Fast DDS (3 s) and some


_FROM_MSG = object()  # publish_matched's default: the answer's own episode and step


class RoundNode(Node):
    """Base of the round nodes: rejection counters, stats, safe publishing, periodic status lines."""

    def __init__(self, name: str, *, namespace: str = DEFAULT_NAMESPACE, **kwargs):
        super().__init__(name, namespace=namespace, **kwargs)
        self.reject = Ignored(self.get_logger().warning)
        self.hop = defaultdict(LatencyStats)      # topic -> age of received messages (publish -> callback)
        self.compute = defaultdict(LatencyStats)  # what -> policy / world compute time
        self.publish_failures = 0
        self.resent = 0  # round messages published again (answers to a re-sent observation)
        self.status_period = declare(self, "status_period", 5.0,
                                     "seconds between status lines (0: none); settable at run time",
                                     read_only=False, minimum=0.0, on_change=self._set_status_period)
        self._next_status = time.monotonic() + self.status_period
        self._round_clock = self.get_clock()
        self.rounds = 0
        self._cpu_marks = None  # (rounds, process CPU s) at the first and the latest round
        self._matched_episode = None  # the episode whose first answers waited for their peers

    def count_round(self) -> None:
        """One more round answered; keeps this process's CPU time per round (in stats())."""
        self.rounds += 1
        mark = (self.rounds, time.process_time())
        self._cpu_marks = (mark, mark) if self._cpu_marks is None else (self._cpu_marks[0], mark)

    # -- publishing
    def _resend(self, publisher, msg) -> None:
        """Publish the current round's answer again (same key; receivers ignore a copy they already have)."""
        self.resent += 1
        self.publish(publisher, msg)

    def publish(self, publisher, msg) -> bool:
        """publish with retries on RCLError ('Failed to publish' on an overloaded machine); a failure that
        persists (or a context already shut down) is logged and counted, never raised."""
        try:
            publish_with_retry(publisher, msg)
            return True
        except RCLError as err:
            self.publish_failures += 1
            if rclpy.ok(context=self.context):
                self.get_logger().error(f"failed to publish on {publisher.topic_name}: {err}")
            return False

    def declare_match_timeouts(self) -> None:
        """A controller's parameters for the wait of `publish_matched`."""
        self.match_timeout = declare(self, "match_timeout", 2.0, "seconds an episode's first answers wait until "
                                     "each answer topic has 1 + observers matched subscriptions", minimum=0.0)
        # Under load, discovery between freshly started nodes took over 2 s (a recorder lost a whole first
        # episode's answers); the env's first round waits its peer_timeout (30 s) for them.
        self.startup_match_timeout = declare(
            self, "startup_match_timeout", 20.0, "the same wait for the node's first episode, while the "
            "system's nodes may still be discovering each other (below the env's peer_timeout)", minimum=0.0)

    def publish_matched(self, pub, msg, publishers=None, starts=_FROM_MSG) -> bool:
        """Publish; at an episode's first step, first wait (up to `self.match_timeout`; the node's first episode,
        `startup_match_timeout`) until each of the node's round publishers has its `self.min_subscribers` peers,
        so that no peer misses the episode's first answers. All of them at once: waits one after another
        (termination, then action) would add up past the env's action_timeout, and a late-matched action writer
        would lose a recorder the first actions. `starts`: the episode whose first step `msg` answers (a batch's
        first new one), or None; by default `msg`'s own episode at its step 0."""
        publishers = publishers or (pub,)
        episode = (msg.episode if msg.step == 0 else None) if starts is _FROM_MSG else starts
        if episode is not None and self._matched_episode != episode:
            timeout = self.match_timeout if self._matched_episode is not None else max(
                self.match_timeout, self.startup_match_timeout)
            self._matched_episode = episode
            if not wait_until(lambda: all(p.get_subscription_count() >= self.min_subscribers for p in publishers),
                              timeout, 0.005):
                short = [f"{p.topic_name} {p.get_subscription_count()}/{self.min_subscribers}" for p in publishers
                         if p.get_subscription_count() < self.min_subscribers]
                self.get_logger().warning(f"subscribers after {timeout:g} s: {', '.join(short)}; "
                                          "publishing anyway")
        return self.publish(pub, msg)

    # -- receiving
    def subscribe_rounds(self, message_type, topic: str, batch_type, batch_topic: str, layout, handle) -> None:
        """Subscribe a round topic and its batched twin (docs/design.md §2, "Batched rounds") with one handler:
        `handle(elements, topic, stamp)` gets a message as a list of one, a batch message as its elements (a
        malformed batch is counted invalid and dropped)."""
        def on_batch(msg):
            elements = self.split_batch(layout, msg, batch_topic)
            if elements is not None:
                handle(elements, batch_topic, msg.header.stamp)

        self.create_subscription(message_type, topic, lambda msg: handle([msg], topic, msg.header.stamp), ROUND_QOS)
        self.create_subscription(batch_type, batch_topic, on_batch, ROUND_QOS)

    def split_batch(self, layout, msg, topic: str) -> list | None:
        """The elements of a batch message (hcrl_ros.batches), or None: its arrays disagree, and it is refused
        whole (counted invalid on `topic`)."""
        try:
            return layout.split(msg)
        except BatchShapeError as err:
            self.reject(topic, "invalid", str(err))
            return None

    def stamp(self):
        return self._round_clock.now().to_msg()

    def age(self, stamp) -> float:
        """Seconds from a message's header stamp to now: its hop's latency (one machine, one clock)."""
        return self._round_clock.now().nanoseconds * 1e-9 - (stamp.sec + stamp.nanosec * 1e-9)

    # -- shutdown
    def on_stop(self) -> None:
        """Called once when the main loop ends (SIGINT / SIGTERM), the context still valid: a node's last
        messages. Subclasses override."""

    def wait_for_acknowledgements(self, timeout: float = ACK_TIMEOUT) -> bool:
        """Wait, at most `timeout` s for all publishers together, until every reliable subscriber has
        acknowledged what this node published (see the module doc); logs and returns False if not."""
        from rclpy.duration import Duration

        deadline = time.monotonic() + timeout
        late = [pub.topic_name for pub in self.publishers
                if not pub.wait_for_all_acked(Duration(seconds=max(0.0, deadline - time.monotonic())))]
        if late:
            self.get_logger().warning(f"not acknowledged by every subscriber within {timeout:g} s: {', '.join(late)}")
        return not late

    # -- status
    def _set_status_period(self, seconds: float) -> None:
        self.status_period = seconds
        self._next_status = time.monotonic() + seconds

    def tick(self) -> None:
        """Called by the main loop between events; subclasses extend (call super().tick())."""
        if self.status_period > 0 and time.monotonic() >= self._next_status:
            self._next_status = time.monotonic() + self.status_period
            self.get_logger().info(self.status_line())

    def status_line(self) -> str:
        return f"ignored: {self.reject.summary()}"

    def stats(self) -> dict:
        return {
            "node": self.get_fully_qualified_name(),
            "ignored": dict(self.reject.counts),
            "publish_failures": self.publish_failures,
            "resent": self.resent,
            "hop_latency": {k: v.as_dict() for k, v in self.hop.items()},
            "compute": {k: v.as_dict() for k, v in self.compute.items()},
            "cpu_us_per_round": self._cpu_per_round(),
        }

    def _cpu_per_round(self) -> float | None:
        if self._cpu_marks is None or self._cpu_marks[1][0] == self._cpu_marks[0][0]:
            return None
        (r0, c0), (r1, c1) = self._cpu_marks
        return round(1e6 * (c1 - c0) / (r1 - r0), 1)


def spin(node: RoundNode, executor, stop=None, poll: float = 0.05) -> None:
    """Drive `executor` until the node's context shuts down or `stop` becomes true, calling node.tick()
    between events."""
    from rclpy.executors import ExternalShutdownException

    context = node.context
    try:
        while rclpy.ok(context=context) and not stop:
            executor.spin_once(timeout_sec=poll)
            node.tick()
    except ExternalShutdownException:
        pass


def run_node(make_node, args=None) -> int:
    """Console-script main: init rclpy (with ROS args from argv), build the node (a startup error such as a
    bad parameter value exits with code 2 and one clear line), spin until SIGINT/SIGTERM, publish the last
    messages (node.on_stop()), log final statistics, clean up."""
    from rclpy.exceptions import ParameterException
    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions

    from hcrl_ros.processes import StopSignals

    # Our handlers, not rclpy's: the node logs its final statistics and destroys itself while the context is
    # still valid, then shuts rclpy down.
    stop = StopSignals().install()
    rclpy.init(args=sys.argv if args is None else args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        try:
            node = make_node()
        except (ValueError, RuntimeError, ParameterException) as err:
            print(f"error: {err}", file=sys.stderr, flush=True)
            return 2
        executor = EventsExecutor(context=node.context)
        executor.add_node(node)
        spin(node, executor, stop)
        node.on_stop()
        node.get_logger().info("final stats " + json.dumps(node.stats()))
        executor.shutdown()
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        stop.restore()
