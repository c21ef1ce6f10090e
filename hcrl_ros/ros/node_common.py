"""What the three round nodes (env, meta controller, subtask controller) share: the round-key protocol,
rejection counters that log once per kind, safe publishing, latency statistics and the main loop.

Round protocol. Every round message carries (episode, step). A node keeps the key of the round it is in and
classifies each incoming key against it:
  ok           the message it waits for
  duplicate    the key it already handled (a second copy)
  stale        an older key (an earlier step or episode)
  out_of_order a key further ahead than the next one expected (a skipped step, a future episode's step > 0)
  invalid      an id out of range or a malformed field (convert.Rejected)
  mismatched   an instruction list that is not the one the env's observations name (another run id or
               another digest: docs/design.md §2)
Ignored messages are counted per kind; the first of each kind is logged with its detail, later ones only
show in the periodic status line and the final statistics.

Env runs. Every observation carries the run id its env node drew at start. The controllers follow the run
of the observations: one with a run id other than the run followed so far (an env restarted) starts afresh,
as a node that has just started does (it joins at that observation).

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

from hcrl_ros.batches import OBSERVATION_BATCH, BatchShapeError
from hcrl_ros.ros import convert as C
from hcrl_ros.ros.params import declare
from hcrl_ros.ros.qos import DEFAULT_NAMESPACE, publish_with_retry, wait_until
from hcrl_ros.rounds.keys import Ignored, classify_answer, classify_next

ACK_TIMEOUT = 3.5  # s: one heartbeat period of Fast DDS (3 s) and some


class LatencyStats:
    """Running mean / max of a duration in seconds, reported in microseconds."""
    __slots__ = ("n", "total", "max")

    def __init__(self):
        self.n, self.total, self.max = 0, 0.0, 0.0

    def add(self, seconds: float) -> None:
        self.n += 1
        self.total += seconds
        if seconds > self.max:
            self.max = seconds

    def as_dict(self) -> dict:
        return {"n": self.n, "mean_us": round(1e6 * self.total / self.n, 1) if self.n else None,
                "max_us": round(1e6 * self.max, 1) if self.n else None}


class WorldPolicies:
    """A controller's policy for each world of the observations it follows (Observation.world): made by
    `make(world)` on the first observation of that world (the 2D one at the node's start, so that a bad
    parameter stops it); a world it has none for (a learned policy in the 3D world) rejects the observation
    with the policy's reason."""

    def __init__(self, make):
        self.make = make
        self._made: dict[str, object] = {}
        self.get("original")

    def get(self, world: str):
        family = C.world_spec(world).name
        if family not in self._made:
            try:
                self._made[family] = self.make(world)
            except ValueError as err:  # PolicyError
                if not self._made:
                    raise  # at start: the node's parameters are wrong
                self._made[family] = C.Rejected(str(err))
        policy = self._made[family]
        if isinstance(policy, C.Rejected):
            raise policy
        return policy


class Lane:
    """A controller's state of one episode of a batched env (docs/design.md §2, "Batched rounds"): the key of its
    round, its digest and policy slot; the controllers add their own per-episode fields."""

    def __init__(self, episode: int, slot: int):
        self.episode, self.slot = episode, slot
        self.current: tuple[int, int] | None = None
        self.digest = ""
        self.new = True  # no round of it handled yet


class Lanes:
    """The episodes of the batched env run followed, by episode number; each holds a policy slot (the lowest
    free one) while it runs."""

    def __init__(self):
        self.by_episode: dict[int, Lane] = {}
        self._free: list[int] = []
        self._slots = 0
        self.max_episode = -1  # the highest episode seen in this run (the env numbers them in order)

    def __len__(self):
        return len(self.by_episode)

    def get(self, episode: int) -> Lane | None:
        return self.by_episode.get(episode)

    def open(self, episode: int) -> Lane:
        if self._free:
            slot = self._free.pop()
        else:
            slot, self._slots = self._slots, self._slots + 1
        lane = self.by_episode[episode] = Lane(episode, slot)
        self.max_episode = max(self.max_episode, episode)
        return lane

    def close(self, episode: int) -> None:
        lane = self.by_episode.pop(episode, None)
        if lane is not None:
            self._free.append(lane.slot)
            self._free.sort(reverse=True)

    def clear(self) -> None:
        self.by_episode.clear()
        self._free, self._slots, self.max_episode = [], 0, -1


class RoundAnswers:
    """A controller's answers to the current round of a batched env: each answer message as it is sent, and
    all of the round's elements in one batch message (`resend`) for when the env re-sends the round."""

    def __init__(self, layout, message_type):
        self.layout, self.message_type = layout, message_type
        self.start()

    def start(self) -> None:
        """A new round: nothing answered yet."""
        self.resend, self.elements = self.message_type(), []

    def __bool__(self) -> bool:
        return bool(self.elements)

    def add(self, elements: list, stamp):
        """The batch message of `elements` (single messages), stamped; the round's `resend` then holds them
        too (most rounds have one answer message: that one)."""
        out = self.layout.pack(self.message_type(), elements)
        out.header.stamp = stamp
        self.resend = out if not self.elements else self.layout.pack(self.resend, self.elements + elements)
        self.resend.header.stamp = stamp
        self.elements += elements
        return out


_NODE_CURRENT = object()  # accept_answer's default: the node's own current round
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
        self.run_id: str | None = None  # the env run whose observations this node follows
        self.run_changes = 0            # times the observations' run id changed (an env restarted)
        self.episode_digest = ""        # instructions_digest of the episode of the observations followed
        self.spec = C.SPEC_2D           # the world of the observations followed: what the answers' ids name
        self._matched_episode = None  # the episode whose first answers waited for their peers
        self.round_publishers: tuple = ()  # the node's answers' publishers (set by the node): matched together
        self.world_policies: WorldPolicies | None = None  # a controller's: sets self.policy per observation
        self.lanes = Lanes()  # the episodes of a batched env (its ObservationBatch messages)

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
        publishers = publishers or self.round_publishers or (pub,)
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
    def accept_observation(self, msg, on_duplicate=None):
        """The observation's grid if `msg` is the round after `self.current` (or of another env run: then
        `self.current` is None and `on_new_run()` has been called); else None, the message rejected and
        counted (and `on_duplicate()` called for a copy of the current round: the env re-sent it, so a peer
        may have missed our answers)."""
        checked = self._check_observation(msg, self.current, self.episode_digest, on_duplicate)
        if checked is None:
            return None
        grid, run_id, digest = checked
        if run_id != self.run_id:
            self._follow_run(run_id, msg)
        self.episode_digest = digest
        return grid

    def _check_observation(self, msg, current, episode_digest: str, on_duplicate=None, topic: str = "observation",
                           kind: str | None = None, hop: bool = True):
        """(grid, run id, digest) of an observation that starts the round after `current` (the round of the
        episode of `episode_digest`; another run's joins anywhere), the policy of its world set; else None, the
        message rejected and counted (`kind`: the caller's classification instead of classify_next's)."""
        key = (msg.episode, msg.step)
        try:
            run_id, digest = C.observation_binding(msg)
        except C.Rejected as err:
            self.reject(topic, "invalid", f"episode {key[0]} step {key[1]}: {err}")
            return None
        new_run = run_id != self.run_id
        if kind is None:
            kind = classify_next(key, None if new_run else current)
        if kind == "ok" and not new_run and current is not None and key[0] == current[0] \
                and digest != episode_digest:  # an episode keeps its list: another digest is not the env's
            self.reject(topic, "mismatched", f"episode {key[0]} step {key[1]}: digest {digest}, the "
                                             f"episode's is {episode_digest}")
            return None
        if kind != "ok":
            self.reject(topic, kind, f"episode {key[0]} step {key[1]} (current: {current})")
            if kind == "duplicate" and on_duplicate is not None:
                on_duplicate()
            return None
        try:
            grid = C.observation_from_msg(msg)
            if self.world_policies is not None:
                self.policy = self.world_policies.get(msg.world)
        except C.Rejected as err:
            self.reject(topic, "invalid", f"episode {key[0]} step {key[1]}: {err}")
            return None
        self.spec = C.world_spec(msg.world)  # what the ids of this round's answers name
        if hop:  # (a batch's: once per batch message)
            self.hop[topic].add(self.age(msg.header.stamp))
        return grid, run_id, digest

    def _follow_run(self, run_id: str, msg) -> None:
        """Observations of another env run (a restarted env): forget the run followed so far."""
        if self.run_id is not None:
            self.run_changes += 1
        self.get_logger().info(
            f"following env run {run_id} from episode {msg.episode} step {msg.step}"
            + (f" (was run {self.run_id} at {self.current})" if self.run_id is not None else ""),
            throttle_duration_sec=5.0)
        self.run_id, self.current = run_id, None
        self.lanes.clear()
        self.on_new_run()

    def accept_observation_batch(self, msg, on_duplicate=None, open_lane=None, close_lane=None) -> list:
        """[(lane, observation, grid)] of the ObservationBatch elements that start their episode's next round
        (`observation`: the element, with an Observation's fields), each checked as accept_observation checks an
        Observation (counted per kind on `observation_batch`). A lane is opened (`open_lane(lane)`) for a new
        episode (step 0 of an episode after the last one seen, or anything when this node joins) and closed
        (`close_lane(lane)`) at its terminal observation (an element with done) or when an accepted batch no
        longer has it (aborted). A batch of copies only calls `on_duplicate()`."""
        topic, accepted, duplicates, seen = "observation_batch", [], 0, set()
        elements = self.split_batch(OBSERVATION_BATCH, msg, topic)
        if elements is None:
            return accepted
        joining = not len(self.lanes)  # the first batch heard of a run: its episodes join at any step
        for o in elements:
            if o.done:
                continue
            key = (o.episode, o.step)
            run_id = o.run_id
            same_run = run_id == self.run_id
            lane = self.lanes.get(o.episode) if same_run else None
            kind = None
            if lane is None and same_run and not joining:
                kind = ("ok" if o.step == 0 and o.episode > self.lanes.max_episode
                        else "stale" if o.episode <= self.lanes.max_episode else "out_of_order")
            elif lane is None:
                kind = "ok"  # joining a run (the first batch heard, or an env restarted)
            checked = self._check_observation(o, lane.current if lane else None, lane.digest if lane else "",
                                              topic=topic, kind=kind, hop=False)
            if checked is None:
                duplicates += lane is not None and key == lane.current
                seen.add(o.episode)
                continue
            grid, run_id, digest = checked
            if run_id != self.run_id:
                self._follow_run(run_id, o)
                accepted, seen, joining = [], set(), True
            if lane is None:
                lane = self.lanes.open(o.episode)
                if open_lane is not None:
                    open_lane(lane)
            else:
                lane.new = False
            lane.current, lane.digest = key, digest
            seen.add(o.episode)
            accepted.append((lane, o, grid))
        for o in elements:
            if not o.done:
                continue
            lane = self.lanes.get(o.episode) if o.run_id == self.run_id else None
            if lane is not None and classify_next((o.episode, o.step), lane.current) == "ok":
                seen.discard(o.episode)
                self._close_lane(lane, close_lane)
        if accepted:
            self.hop[topic].add(self.age(msg.header.stamp))
            for episode in [e for e in self.lanes.by_episode if e not in seen]:  # aborted by the env
                self._close_lane(self.lanes.get(episode), close_lane)
        elif duplicates and on_duplicate is not None:
            on_duplicate()
        return accepted

    def split_batch(self, layout, msg, topic: str) -> list | None:
        """The elements of a batch message (hcrl_ros.batches), or None: its arrays disagree, and it is refused
        whole (counted invalid on `topic`)."""
        try:
            return layout.split(msg)
        except BatchShapeError as err:
            self.reject(topic, "invalid", str(err))
            return None

    def _close_lane(self, lane: Lane, close_lane) -> None:
        if close_lane is not None:
            close_lane(lane)
        self.lanes.close(lane.episode)

    def on_new_run(self) -> None:
        """Drop what belongs to the env run followed before (subclasses extend); `self.current` is None."""

    def accept_answer(self, topic: str, msg, convert, *, answered: bool, last_key=None, state: str = "",
                      on_duplicate=None, current=_NODE_CURRENT, hop: bool = True):
        """`convert(msg)` if `msg` answers the current round (see classify_answer; `current`: the round of a
        batch's episode instead of the node's); else None, the message rejected and counted (`state`: extra
        words for the log) and `on_duplicate(key)` called for a copy."""
        key = (msg.episode, msg.step)
        current = self.current if current is _NODE_CURRENT else current
        kind = classify_answer(key, current, answered, last_key)
        if kind != "ok":
            self.reject(topic, kind, f"episode {key[0]} step {key[1]} (current: {current}{state})")
            if kind == "duplicate" and on_duplicate is not None:
                on_duplicate(key)
            return None
        try:
            value = convert(msg)
        except C.Rejected as err:
            self.reject(topic, "invalid", f"episode {key[0]} step {key[1]}: {err}")
            return None
        if hop:  # (a batch's: once per batch message)
            self.hop[topic].add(self.age(msg.header.stamp))
        return value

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
            "run_id": self.run_id,
            "run_changes": self.run_changes,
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
