"""The recorder node: every hcrl topic, serialized, into a rosbag2-style MCAP bag (hcrl_ros.ros.bag).

    python -m hcrl_ros.ros.recorder_node --ros-args -r __ns:=/hcrl -p bag_path:=out/run1

Subscribes with raw (serialized) subscriptions to each topic of hcrl_ros.ros.qos.TOPICS, resolved under the
node's namespace (default /hcrl), with that topic's QoS (transient_local for the latched ones, so a late
recorder still gets the current instruction list and the last episode summaries) and a deeper history, so
bursts wait in the reader instead of being overwritten. Each message is written as received: log time =
receive time (ns since the epoch, never decreasing), publish time = the header stamp (or the receive
time). A topic's channel is created on its first message, with the QoS its publishers offer (from
discovery, as rosbag2 records them) and its type hash.

Parameters: bag_path (default ./hcrl_bag_<UTC time>; must not exist or be empty), compression (zstd | lz4
| none), chunk_size (bytes, default 256 KiB), flush_period and metadata_period (s), topics (names to record;
default all), status_period (s; 0 = quiet).

SIGINT / SIGTERM: drain what has arrived, write the summary section and the final metadata.yaml, exit 0.
SIGKILL: the bag keeps every chunk already flushed (at most chunk_size bytes or flush_period seconds are
lost); readers in hcrl_ros.ros.bag read it, and `hcrl bag repair` makes it a complete bag again.

bench_recorder(): messages/s the recorder writes from a flood publisher (`hcrl bag bench`).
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

from hcrl_ros.ros import qos as Q
from hcrl_ros.ros.bag import (BagWriter, DEFAULT_CHUNK_SIZE, DEFAULT_FLUSH_PERIOD, DEFAULT_METADATA_PERIOD,
                              message_definition, qos_to_dict)

NODE_NAME = "recorder"
DEFAULT_NAMESPACE = "/hcrl"
RECORDER_DEPTH = 1000  # reader history of each subscription: room for bursts


def message_class(type_name: str):
    """'pkg/msg/Type' -> the generated Python class."""
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def _recorder_qos(profile: QoSProfile) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=max(RECORDER_DEPTH, profile.depth),
        reliability=profile.reliability,
        durability=profile.durability,
    )


def make_executor(context):
    """EventsExecutor where it works (5-10x the one-way throughput, DESIGN.md section 5), else single-threaded.
    Either way, drive it with spin_once in a loop: EventsExecutor.spin() never returns after shutdown."""
    try:
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    except Exception:  # pragma: no cover - older rclpy
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)


def default_bag_path() -> str:
    return "hcrl_bag_" + datetime.now(timezone.utc).strftime("%Y_%m_%d-%H_%M_%S")


class RecorderNode(Node):
    """Records the hcrl topics of its namespace. Call close() (or stop the run loop) to finish the bag."""

    def __init__(self, bag_path: str | None = None, *, context=None, namespace: str = DEFAULT_NAMESPACE,
                 topics: list[str] | None = None, **writer_options):
        super().__init__(NODE_NAME, namespace=namespace, context=context)
        p = self.declare_parameter
        bag_path = p("bag_path", bag_path or "").value or default_bag_path()
        compression = p("compression", writer_options.pop("compression", "zstd")).value
        chunk_size = p("chunk_size", writer_options.pop("chunk_size", DEFAULT_CHUNK_SIZE)).value
        flush_period = p("flush_period", float(writer_options.pop("flush_period", DEFAULT_FLUSH_PERIOD))).value
        metadata_period = p("metadata_period",
                            float(writer_options.pop("metadata_period", DEFAULT_METADATA_PERIOD))).value
        self.status_period = p("status_period", float(writer_options.pop("status_period", 0.0))).value
        wanted = p("topics", topics or [""]).value
        wanted = [t for t in (wanted or []) if t]

        self.bag_path = Path(bag_path)
        self.writer = BagWriter(self.bag_path, compression=compression, chunk_size=int(chunk_size),
                                flush_period=float(flush_period), metadata_period=float(metadata_period),
                                custom_data={"hcrl_namespace": self.get_namespace(),
                                             "hcrl_recorder": f"{self.get_namespace().rstrip('/')}/{NODE_NAME}"},
                                **writer_options)
        self._types: dict[str, str] = {}
        self._table_qos: dict[str, QoSProfile] = {}
        self._definitions: dict[str, str] = {}
        self._last_log_time = 0
        self.received = 0
        self._recorder_subscriptions = []
        for name, (type_name, profile) in Q.TOPICS.items():
            resolved = self.resolve_topic_name(name)
            if wanted and not any(w in (name, resolved, resolved.rsplit("/", 1)[-1]) for w in wanted):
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


def run(node: RecorderNode, executor, should_stop, poll: float = 0.05) -> None:
    """Spin until should_stop() (or the context shuts down), then drain briefly."""
    while not should_stop() and node.context.ok():
        executor.spin_once(timeout_sec=poll)
        node.tick()
    # Drain what DDS already delivered to our readers (bounded).
    deadline = time.monotonic() + 0.3
    before = -1
    while node.context.ok() and time.monotonic() < deadline and node.received != before:
        before = node.received
        for _ in range(200):
            executor.spin_once(timeout_sec=0.01)
            if node.received == before:
                break


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    stop = {"signal": None}

    def on_signal(signum, frame):
        stop["signal"] = signum

    # Our own handlers: the bag must be finished before rclpy shuts the context down.
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    context = rclpy.get_default_context()
    node = None
    try:
        node = RecorderNode(context=context)
        executor = make_executor(context)
        executor.add_node(node)
        print(f"recorder: recording to {node.bag_path}", flush=True)
        run(node, executor, lambda: stop["signal"] is not None)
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


# ---------------------------------------------------------------------------------------------- benchmark
def bench_recorder(seconds: float = 3.0, rate: float = 0.0, compression: str = "zstd",
                   namespace: str = "/hcrl_bench", work_dir: str | None = None) -> dict:
    """Messages/s the recorder node writes: start it as a process, flood it from this process with
    Observation messages (1.9 kB, pre-serialized, published raw) for `seconds`, SIGINT it, count the bag.
    Also times the bag writer alone (no DDS) on the same machine, as a baseline. Uses a private random
    ROS_DOMAIN_ID on localhost unless ROS_DOMAIN_ID is set. Returns a dict (format_bench prints it)."""
    import random
    import subprocess
    import tempfile

    import numpy as np
    from rclpy.serialization import serialize_message

    import hcrl_msgs.msg as M
    from hcrl_ros.ros.bag import BagReader, inspect_bag

    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(101, 200)))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})

    rng = np.random.default_rng(0)
    payloads = []
    for i in range(64):
        m = M.Observation(episode=0, step=i, channels=18, height=10, width=10, map_size=10)
        m.grid = (rng.random(1800) < 0.1).astype(np.uint8).tolist()
        m.current_instruction_text = "Pick up all milk"
        payloads.append(serialize_message(m))

    tmp = tempfile.mkdtemp(prefix="hcrl_bench_", dir=work_dir)
    # 1. the writer alone
    writer_bag = Path(tmp) / "writer_only"
    w = BagWriter(writer_bag, compression=compression)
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

    # 2. through DDS into the recorder process
    bag = Path(tmp) / "recorded"
    proc = subprocess.Popen(
        [sys.executable, "-u", "-m", "hcrl_ros.ros.recorder_node", "--ros-args", "-r", f"__ns:={namespace}",
         "-p", f"bag_path:={bag}", "-p", f"compression:={compression}", "-p", "topics:=[observation]"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    context = None
    try:
        from rclpy.context import Context

        context = Context()
        rclpy.init(context=context)
        node = Node("recorder_bench_publisher", namespace=namespace, context=context)
        pub = node.create_publisher(M.Observation, "observation", Q.ROUND_QOS)
        if not Q.wait_for_subscribers(pub, 1, timeout=30.0):
            raise RuntimeError("the recorder's subscription never matched")
        time.sleep(0.2)
        sent, failed = 0, 0
        period = 1.0 / rate if rate > 0 else 0.0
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
        pub_seconds = time.perf_counter() - t0
        pub.wait_for_all_acked(Duration(seconds=5.0))
        time.sleep(0.5)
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
    times = [m.log_time for m in BagReader(bag, decode=False)]
    span = (times[-1] - times[0]) / 1e9 if len(times) > 1 else 0.0
    recorded = summary.message_count
    return {
        "seconds": seconds,
        "compression": compression,
        "published": sent,
        "publish_failures": failed,
        "publish_rate_msg_s": sent / pub_seconds if pub_seconds else 0.0,
        "recorded": recorded,
        "lost": sent - recorded,
        "recorded_rate_msg_s": recorded / span if span else 0.0,
        "message_bytes": len(payloads[0]),
        "bag_bytes": sum(summary.file_sizes.values()),
        "bag_complete": summary.complete,
        "writer_only_rate_msg_s": writer_rate,
        "recorder_exit_code": proc.returncode,
        "recorder_output_tail": (out or "")[-500:],
        "work_dir": tmp,
    }


def format_bench(r: dict) -> str:
    return (f"recorder bench ({r['seconds']:.1f} s flood, {r['message_bytes']} B Observation, {r['compression']}):\n"
            f"  published  {r['published']:>8} msgs  {r['publish_rate_msg_s']:>9.0f} msg/s"
            f"{'  (' + str(r['publish_failures']) + ' publish failures)' if r['publish_failures'] else ''}\n"
            f"  recorded   {r['recorded']:>8} msgs  {r['recorded_rate_msg_s']:>9.0f} msg/s  "
            f"(lost {r['lost']}, bag {r['bag_bytes'] / 1e6:.2f} MB, complete={r['bag_complete']})\n"
            f"  bag writer alone (no DDS)   {r['writer_only_rate_msg_s']:>9.0f} msg/s\n"
            f"  bags in {r['work_dir']}")


if __name__ == "__main__":
    sys.exit(main())
