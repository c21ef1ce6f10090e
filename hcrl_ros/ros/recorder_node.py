"""The recorder node: every hcrl topic, serialized, into a rosbag2-style MCAP bag (hcrl_ros.bags).

    python -m hcrl_ros.ros.recorder_node --ros-args -r __ns:=/hcrl -p bag_path:=out/run1

Subscribes with raw (serialized) subscriptions to each topic of hcrl_ros.ros.qos.RECORDED_TOPICS (the six
protocol topics and the env's `view/image` picture, when the env publishes it), resolved under the
node's namespace (default /hcrl), with that topic's reliability and durability (transient_local for the
latched ones, so a late recorder still gets the current instruction list and the last episode summaries)
and a keep_all reader history (see _recorder_qos). Each message is written as received: log time =
receive time (ns since the epoch, never decreasing), publish time = the header stamp (or the receive
time). A topic's channel is created on its first message, with the QoS its publishers offer (from
discovery, as rosbag2 records them) and its type hash.

Parameters: bag_path, compression, chunk_size, flush_period, metadata_period, topics, status_period,
drain_quiet, drain_timeout (see below); `ros2 param describe /hcrl/recorder NAME` gives each one's type, range
and meaning (declared in RecorderNode.__init__, with its default). All are read-only but `status_period`. A
bad one (an existing bag path, an unknown compression or topic) exits with code 2 and one line, before
anything is created.

SIGINT / SIGTERM: keep recording what DDS delivers until nothing has come for drain_quiet seconds (at most
drain_timeout seconds after the signal; a second signal ends it at once), then write the summary section and
the final metadata.yaml, exit 0. What DDS has delivered stays in our readers' histories though its
publisher's process may be gone (hcrl run stops the recorder last), and a publisher stopped with us may
still be sending its last messages (a launch file's Ctrl-C reaches every node at once; the env's summary of
the interrupted episode comes then).
`ros2 bag record` instead stops its subscriptions and closes the bag at once (rosbag2_transport
RecorderImpl::stop), losing what its executor had not yet taken.
SIGKILL: the bag keeps every chunk already flushed (at most chunk_size bytes or flush_period seconds are
lost); readers in hcrl_ros.bags read it, and `hcrl bag repair` makes it a complete bag again.

bench_recorder(): messages/s the recorder writes from a flood publisher (`hcrl bench recorder`).
"""
from __future__ import annotations

import importlib
import os
import signal
import sys
import time
from datetime import datetime, timezone
from functools import partial
from pathlib import Path

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile
from rclpy.signals import SignalHandlerOptions

from hcrl_ros.bags import BagWriter, inspect_bag, message_definition, qos_to_dict
from hcrl_ros.bags.format import DEFAULT_CHUNK_SIZE, DEFAULT_FLUSH_PERIOD, DEFAULT_METADATA_PERIOD
from hcrl_ros.bags.writer import COMPRESSIONS
from hcrl_ros.processes import StopSignals
from hcrl_ros.ros import qos as Q
from hcrl_ros.ros.params import declare

NODE_NAME = "recorder"
DEFAULT_NAMESPACE = "/hcrl"
RECORDER_DEPTH = 1000  # (ignored by keep_all; kept for a keep_last variant)


def message_class(type_name: str):
    """'pkg/msg/Type' -> the generated Python class."""
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def _recorder_qos(profile: QoSProfile) -> QoSProfile:
    """The topic's reliability and durability (so it matches what the system offers, latched topics
    included) with a keep_all reader history. A keep_all reader does not acknowledge samples it has no room
    for, so a publisher that waits for acknowledgements (replay --fast, bench 'acked') is slowed to what the
    recorder writes and nothing is lost; a keep_last reader acknowledges on arrival and then overwrites what
    its callback has not taken yet (measured: 7% lost at 17k msg/s with keep_last(1000), none with keep_all).
    History does not take part in QoS matching, and a keep_last publisher never blocks on it."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL,
        depth=max(RECORDER_DEPTH, profile.depth),
        reliability=profile.reliability,
        durability=profile.durability,
    )


def make_executor(context):
    """EventsExecutor where it works (5-10x the one-way throughput, docs/design.md §6), else single-threaded.
    Either way, drive it with spin_once in a loop: EventsExecutor.spin() never returns after shutdown."""
    try:
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    except Exception:  # pragma: no cover - older rclpy
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)


def _bag_path_problem(path: str) -> str | None:
    """Why the recorder cannot create its bag at `path`, or None ('' is the default path)."""
    if path and os.path.exists(path) and not (os.path.isdir(path) and not os.listdir(path)):
        return "it exists and is not an empty directory"
    return None


def default_bag_path() -> str:
    return "hcrl_bag_" + datetime.now(timezone.utc).strftime("%Y_%m_%d-%H_%M_%S")


class RecorderNode(Node):
    """Records the hcrl topics of its namespace. Call close() (or stop the run loop) to finish the bag."""

    def __init__(self, *, context=None, namespace: str = DEFAULT_NAMESPACE, **kwargs):
        super().__init__(NODE_NAME, namespace=namespace, context=context, **kwargs)
        bag_path = declare(self, "bag_path", "", "bag directory to create; it must not exist, or be empty "
                           "('': ./hcrl_bag_<UTC time>)", check=_bag_path_problem) or default_bag_path()
        compression = declare(self, "compression", "zstd", "compression of the MCAP chunks",
                              choices=COMPRESSIONS)
        chunk_size = declare(self, "chunk_size", DEFAULT_CHUNK_SIZE, "bytes of messages per MCAP chunk; each "
                             "finished chunk is flushed at once (a SIGKILL loses at most one)", minimum=1)
        flush_period = declare(self, "flush_period", DEFAULT_FLUSH_PERIOD, "seconds after which a chunk in "
                               "progress is finished and flushed (0: at every loop turn)", minimum=0.0)
        metadata_period = declare(self, "metadata_period", DEFAULT_METADATA_PERIOD, "seconds between rewrites "
                                  "of metadata.yaml while recording (0: at every loop turn)", minimum=0.0)
        self.status_period = declare(self, "status_period", 0.0, "seconds between status lines (0: none); "
                                     "settable at run time", read_only=False, minimum=0.0,
                                     on_change=self._set_status_period)
        wanted = declare(self, "topics", list(Q.RECORDED_TOPICS), "the topics to record, relative to the namespace or "
                         "full names", check=self._unknown_topics)
        self.drain_quiet = declare(self, "drain_quiet", 0.5, "after SIGINT / SIGTERM, record until nothing has "
                                   "come for this many seconds", minimum=0.0)
        self.drain_timeout = declare(self, "drain_timeout", 5.0, "after SIGINT / SIGTERM, stop recording after "
                                     "this many seconds at most", minimum=0.0)

        self.bag_path = Path(bag_path)
        self.writer = BagWriter(self.bag_path, compression=compression, chunk_size=chunk_size,
                                flush_period=flush_period, metadata_period=metadata_period,
                                custom_data={"hcrl_namespace": self.get_namespace(),
                                             "hcrl_recorder": f"{self.get_namespace().rstrip('/')}/{NODE_NAME}"})
        self._types: dict[str, str] = {}
        self._table_qos: dict[str, QoSProfile] = {}
        self._definitions: dict[str, str] = {}
        self._last_log_time = 0
        self.received = 0
        self._recorder_subscriptions = []
        for name, (type_name, profile) in Q.RECORDED_TOPICS.items():
            resolved = self.resolve_topic_name(name)
            if name not in wanted and resolved not in wanted:
                continue
            self._types[resolved] = type_name
            self._table_qos[resolved] = profile
            if type_name not in self._definitions:
                self._definitions[type_name] = message_definition(type_name)
            sub = self.create_subscription(message_class(type_name), resolved, partial(self._on_message, resolved),
                                           _recorder_qos(profile), raw=True)
            self._recorder_subscriptions.append(sub)
        self.started = time.monotonic()
        self._last_status = self.started
        self.get_logger().info(
            f"recording {len(self._types)} topics ({', '.join(sorted(self._types))}) to {self.bag_path}")

    def _unknown_topics(self, wanted: list[str]) -> str | None:
        known = {n for name in Q.RECORDED_TOPICS for n in (name, self.resolve_topic_name(name))}
        unknown = [w for w in wanted if w not in known]
        if unknown:
            return (f"unknown topic {', '.join(map(repr, unknown))} (known: {', '.join(Q.RECORDED_TOPICS)}, or their "
                    f"full names under {self.get_namespace()})")
        return None

    def _set_status_period(self, seconds: float) -> None:
        self.status_period = seconds
        self._last_status = time.monotonic()

    # -- messages
    def _on_message(self, topic: str, data: bytes) -> None:
        now = time.time_ns()
        if now <= self._last_log_time:  # keep log times non-decreasing (clock steps)
            now = self._last_log_time
        self._last_log_time = now
        if topic not in self.writer.topics:
            self._add_channel(topic)
        self.writer.write(topic, data, now)
        self.received += 1

    def _add_channel(self, topic: str) -> None:
        type_name = self._types[topic]
        offered, type_hash = [], ""
        try:
            for info in self.get_publishers_info_by_topic(topic):
                offered.append(qos_to_dict(info.qos_profile))
                type_hash = type_hash or str(info.topic_type_hash)
            if not type_hash:
                for info in self.get_subscriptions_info_by_topic(topic):
                    type_hash = str(info.topic_type_hash)
                    break
        except Exception as exc:  # graph queries are best effort
            self.get_logger().warning(f"{topic}: no endpoint info ({exc}); recording the table QoS")
        if not offered:  # publisher already gone: what hcrl nodes offer on this topic
            offered = [qos_to_dict(self._table_qos[topic])]
        if not type_hash.startswith("RIHS01_"):
            type_hash = ""
        self.writer.add_topic(topic, type_name, offered, type_hash, self._definitions[type_name])

    def tick(self) -> None:
        self.writer.tick()
        if self.status_period > 0:
            now = time.monotonic()
            if now - self._last_status >= self.status_period:
                self._last_status = now
                self.get_logger().info(f"recorded {self.writer.message_count} messages")

    def close(self) -> dict:
        """Finish the bag (summary + final metadata.yaml) and return a short report."""
        self.writer.close()
        elapsed = time.monotonic() - self.started
        w = self.writer
        span = ((w.end_time - w.start_time) / 1e9) if w.message_count > 1 else 0.0
        return {"bag": str(self.bag_path), "messages": w.message_count, "topics": dict(w.counts),
                "seconds": elapsed, "span_s": span}


def run(node: RecorderNode, executor, should_stop, give_up=lambda: False, poll: float = 0.05) -> dict:
    """Spin until should_stop() (or the context shuts down), then drain: go on until nothing has come for
    node.drain_quiet s, node.drain_timeout s have passed, or give_up(). Returns what the drain took:
    {"messages", "seconds", "quiet"} (quiet: it ended because nothing more came)."""
    while not should_stop() and node.context.ok():
        executor.spin_once(timeout_sec=poll)
        node.tick()
    start = last = time.monotonic()
    before = count = node.received
    quiet = False
    while node.context.ok() and not give_up():
        now = time.monotonic()
        if now - last >= node.drain_quiet:
            quiet = True
            break
        if now - start >= node.drain_timeout:
            break
        executor.spin_once(timeout_sec=min(poll, node.drain_quiet))
        if node.received != count:
            count, last = node.received, time.monotonic()
        node.tick()
    return {"messages": node.received - before, "seconds": time.monotonic() - start, "quiet": quiet}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    # Our own handlers: the bag must be finished before rclpy shuts the context down. The first signal starts
    # the drain, a second one ends it.
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    stop = StopSignals().install()
    context = rclpy.get_default_context()
    node = None
    try:
        try:
            node = RecorderNode(context=context)
        except (ValueError, OSError) as err:  # a bad parameter (nothing created), or a bag it cannot create
            print(f"error: {err}", file=sys.stderr, flush=True)
            return 2
        executor = make_executor(context)
        executor.add_node(node)
        print(f"recorder: recording to {node.bag_path}", flush=True)
        drained = run(node, executor, lambda: bool(stop), lambda: stop.count > 1)
        why = (f"nothing more for {node.drain_quiet:g} s" if drained["quiet"] else
               "a second signal" if stop.count > 1 else f"drain_timeout={node.drain_timeout:g} s")
        print(f"recorder: took {drained['messages']} messages after the stop signal, in {drained['seconds']:.2f} s "
              f"(until {why})", flush=True)
        report = node.close()
        rate = report["messages"] / report["span_s"] if report["span_s"] > 0 else 0.0
        print(f"recorder: wrote {report['messages']} messages to {report['bag']} "
              f"({rate:.0f} msg/s over {report['span_s']:.2f} s of messages)", flush=True)
        return 0
    finally:
        if node is not None:
            try:
                node.writer.close()
            except Exception:
                pass
            node.destroy_node()
        if context.ok():
            rclpy.shutdown(context=context)
        stop.restore()


# ---------------------------------------------------------------------------------------------- benchmark
BENCH_MODES = ("acked", "flood")
# The recorder's goal: the acked run's recorded rate, with nothing lost. A batched env node publishes 4 messages
# per episode step (observation, termination, subtask, action: docs/design.md §2), so this is 5,000 episode-steps/s
# recorded.
TARGET_ACKED_MSG_S = 20_000


def _bench_one(mode: str, seconds: float, rate: float, compression: str, namespace: str, tmp: Path, env: dict,
               payloads: list, window: int = 500) -> dict:
    import subprocess

    import hcrl_msgs.msg as M
    from rclpy.context import Context
    from rclpy.qos import ReliabilityPolicy

    bag = tmp / f"recorded_{mode}"
    proc = subprocess.Popen(
        [sys.executable, "-u", "-m", "hcrl_ros.ros.recorder_node", "--ros-args", "-r", f"__ns:={namespace}",
         "-p", f"bag_path:={bag}", "-p", f"compression:={compression}", "-p", "topics:=[observation]"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    context = None
    sent = failed = 0
    pub_seconds = max_ack = 0.0
    try:
        context = Context()
        rclpy.init(context=context)
        node = Node("recorder_bench_publisher", namespace=namespace, context=context)
        # acked: a keep_last(window) writer that waits for the recorder's acknowledgements whenever its history
        # is full (what `hcrl replay --fast` does): nothing can be overwritten, so nothing is lost.
        # flood / paced: the system's own round QoS, keep_last(100), publishing without waiting.
        qos = (QoSProfile(depth=window, reliability=ReliabilityPolicy.RELIABLE) if mode == "acked"
               else Q.ROUND_QOS)
        pub = node.create_publisher(M.Observation, "observation", qos)
        if not Q.wait_for_subscribers(pub, 1, timeout=30.0):
            raise RuntimeError("the recorder's subscription never matched")
        time.sleep(0.3)
        period = 1.0 / rate if (rate > 0 and mode != "acked") else 0.0
        t0 = time.perf_counter()
        deadline = t0 + seconds
        while True:
            now = time.perf_counter()
            if now >= deadline:
                break
            if period:
                target = t0 + sent * period
                if target > now:
                    time.sleep(target - now)
            try:
                pub.publish(payloads[sent % len(payloads)])
                sent += 1
            except Exception:
                failed += 1
            if mode == "acked" and sent % window == 0:
                t_ack = time.perf_counter()
                pub.wait_for_all_acked(Duration(seconds=5.0))
                max_ack = max(max_ack, time.perf_counter() - t_ack)
        pub_seconds = time.perf_counter() - t0
        pub.wait_for_all_acked(Duration(seconds=5.0))
        time.sleep(0.3)
        node.destroy_node()
    finally:
        if context is not None and context.ok():
            rclpy.shutdown(context=context)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, _ = proc.communicate()
    summary = inspect_bag(bag)
    recorded = summary.message_count
    span = summary.duration_ns / 1e9
    return {
        "mode": mode if not (rate > 0 and mode != "acked") else f"paced {rate:g} msg/s",
        "published": sent, "publish_failures": failed,
        "publish_rate_msg_s": sent / pub_seconds if pub_seconds else 0.0,
        "recorded": recorded, "lost": sent - recorded,
        "recorded_rate_msg_s": recorded / span if span else 0.0,
        "bag_bytes": sum(summary.file_sizes.values()), "bag_complete": summary.complete,
        "max_ack_wait_s": max_ack, "recorder_exit_code": proc.returncode, "recorder_output_tail": (out or "")[-300:],
    }


def bench_recorder(seconds: float = 3.0, rate: float = 0.0, compression: str = "zstd",
                   namespace: str = "/hcrl_bench", modes: tuple = BENCH_MODES, keep: bool = False) -> dict:
    """Messages/s the recorder node writes. Starts the recorder as a process per mode and publishes
    Observation messages (1.9 kB, pre-serialized, raw) at it from this process for `seconds`:
      acked  lossless: a keep_last(500) publisher that waits for acknowledgements whenever its history is
             full -- the recorder's sustained rate with nothing lost;
      flood  the round QoS (keep_last 100) as fast as publish() goes -- what it records when overrun (the
             publisher's history overwrites what the recorder has not acknowledged: 'lost');
    with rate > 0, flood becomes paced at `rate` msg/s. The bag writer alone (no DDS, same payloads) is
    timed as a same-run baseline. Uses a private random ROS_DOMAIN_ID on localhost unless ROS_DOMAIN_ID is
    set. Returns a dict (format_bench prints it); bags are deleted unless keep."""
    import random
    import shutil
    import tempfile

    import numpy as np
    from rclpy.serialization import serialize_message

    import hcrl_msgs.msg as M

    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(101, 200)))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("RMW_FASTRTPS_PUBLICATION_MODE", "ASYNCHRONOUS")  # prompt acknowledgements (replay.py)
    for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "RMW_FASTRTPS_PUBLICATION_MODE"):
        os.environ[key] = env[key]

    rng = np.random.default_rng(0)
    payloads = []
    for i in range(64):
        m = M.Observation(episode=0, step=i, channels=18, height=10, width=10, map_size=10)
        m.grid = (rng.random(1800) < 0.1).astype(np.uint8).tolist()
        m.current_instruction_text = "Pick up all milk"
        payloads.append(serialize_message(m))

    tmp = Path(tempfile.mkdtemp(prefix="hcrl_bench_"))
    try:
        w = BagWriter(tmp / "writer_only", compression=compression)
        w.add_topic("/bench/observation", "hcrl_msgs/msg/Observation", [qos_to_dict(Q.ROUND_QOS)])
        n_writer = 20000
        t = time.perf_counter()
        base = time.time_ns()
        for i in range(n_writer):
            w.write("/bench/observation", payloads[i % len(payloads)], base + i)
            if i % 256 == 0:
                w.tick()
        w.close()
        writer_rate = n_writer / (time.perf_counter() - t)
        runs = [_bench_one(mode, seconds, rate, compression, namespace, tmp, env, payloads) for mode in modes]
    finally:
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)
    acked = [run for run in runs if run["mode"] == "acked"]
    target_met = (all(run["lost"] == 0 and run["bag_complete"] and run["recorded_rate_msg_s"] >= TARGET_ACKED_MSG_S
                      for run in acked) if acked else None)
    return {"seconds": seconds, "compression": compression, "message_bytes": len(payloads[0]),
            "writer_only_rate_msg_s": writer_rate, "runs": runs, "target_acked_msg_s": TARGET_ACKED_MSG_S,
            "target_met": target_met, "cpus": os.cpu_count(),
            "load_average_1min": os.getloadavg()[0], "work_dir": str(tmp) if keep else None}


def bench(args) -> dict:
    """`hcrl bench recorder`: bench_recorder with the command's flags; prints its table unless --json."""
    result = bench_recorder(seconds=args.seconds, rate=args.rate, compression=args.compression,
                            modes=tuple(m for m in args.modes.split(",") if m), keep=args.keep)
    if not args.json:
        print(format_bench(result))
    return result


def format_bench(r: dict) -> str:
    lines = [f"recorder bench: {r['message_bytes']} B Observation, {r['compression']}, {r['seconds']:g} s per run "
             f"({r['cpus']} CPUs, load {r['load_average_1min']:.1f})"]
    for run in r["runs"]:
        lines.append(f"  {run['mode']:<18} published {run['published']:>7} ({run['publish_rate_msg_s']:>7.0f} msg/s)"
                     f"  recorded {run['recorded']:>7} ({run['recorded_rate_msg_s']:>7.0f} msg/s)  lost {run['lost']}"
                     + (f"  publish failures {run['publish_failures']}" if run["publish_failures"] else "")
                     + (f"  longest ack wait {run['max_ack_wait_s'] * 1e3:.0f} ms" if run["max_ack_wait_s"] else "")
                     + ("" if run["bag_complete"] else "  BAG INCOMPLETE"))
    lines.append(f"  bag writer alone (no DDS){'':<14}{r['writer_only_rate_msg_s']:>7.0f} msg/s")
    if r["target_met"] is not None:
        lines.append(f"  target: acked >= {r['target_acked_msg_s']:,} msg/s recorded, none lost: "
                     + ("met" if r["target_met"] else "NOT met"))
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
