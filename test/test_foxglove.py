"""Foxglove decodes every message of our bags: a bag recorded by the real system (`hcrl run --learned --image-rate
2 --bag`: every topic, the view/image pictures too) and a sensor_msgs/msg/Image bag, read with Foxglove's own
TypeScript stack (test/foxglove/decode_bag.mjs: @mcap/core with Foxglove's zstd / lz4 decompressors,
@foxglove/rosmsg, @foxglove/rosmsg2-serialization) and compared, message by message and field by field, with
what Python (mcap_ros2, through bags.BagReader) reads; rosbags decodes every message of the recorded bag to the
same stamps and contents.
The npm packages are installed from test/foxglove/package-lock.json into build/foxglove on first use and reused
while the lock file is unchanged (docs/design.md §6)."""
from __future__ import annotations

import fcntl
import hashlib
import json
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from hcrl_ros import bags as B
from hcrl_ros.ros.qos import BATCH_TOPICS, CAMERA_TOPICS, RECORDED_TOPICS

ROOT = Path(__file__).resolve().parents[1]
FOXGLOVE_SOURCE = ROOT / "test" / "foxglove"
FOXGLOVE_INSTALL = ROOT / "build" / "foxglove"
PACKAGE_FILES = ("package.json", "package-lock.json")


def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"'{name}' is not on PATH: this test decodes bags with Foxglove's TypeScript packages and "
                    f"needs Node.js >= 20 with npm (Debian/Ubuntu: apt-get install nodejs npm)")
    return path


@pytest.fixture(scope="module")
def foxglove() -> list[str]:
    """The command that decodes .mcap files with Foxglove's stack: [node, decode_bag.mjs, modules dir]. Runs
    `npm ci` into build/foxglove when its stamp does not match test/foxglove's package files (first use, or a
    changed lock); a lock file serialises concurrent test runs."""
    node, npm = _tool("node"), _tool("npm")
    version = subprocess.run([node, "--version"], capture_output=True, text=True, timeout=60).stdout.strip()
    if int(version.lstrip("v").split(".")[0]) < 20:
        pytest.fail(f"node {version} is too old: @foxglove/rosmsg2-serialization needs Node.js >= 20")
    digest = hashlib.sha256(b"".join((FOXGLOVE_SOURCE / f).read_bytes() for f in PACKAGE_FILES)).hexdigest()
    FOXGLOVE_INSTALL.mkdir(parents=True, exist_ok=True)
    stamp = FOXGLOVE_INSTALL / "installed.sha256"
    with open(FOXGLOVE_INSTALL / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (stamp.is_file() and stamp.read_text() == digest and (FOXGLOVE_INSTALL / "node_modules").is_dir()):
            stamp.unlink(missing_ok=True)
            for name in PACKAGE_FILES:
                shutil.copyfile(FOXGLOVE_SOURCE / name, FOXGLOVE_INSTALL / name)
            try:  # within pytest's 300 s per test, so that a hung download fails here, saying what hung
                done = subprocess.run([npm, "ci", "--prefix", str(FOXGLOVE_INSTALL), "--ignore-scripts",
                                       "--no-audit", "--no-fund"], capture_output=True, text=True, timeout=200)
            except subprocess.TimeoutExpired:
                pytest.fail(f"npm ci of test/foxglove/package-lock.json into {FOXGLOVE_INSTALL} took over 200 s")
            if done.returncode != 0:
                pytest.fail(f"npm ci of test/foxglove/package-lock.json into {FOXGLOVE_INSTALL} failed "
                            f"(exit {done.returncode}):\n{(done.stdout + done.stderr)[-3000:]}")
            stamp.write_text(digest)
    return [node, str(FOXGLOVE_SOURCE / "decode_bag.mjs"), str(FOXGLOVE_INSTALL)]


def foxglove_decode(foxglove: list[str], bag) -> dict:
    """{(topic, sequence): decoded record} of every message of the bag's .mcap files, as Foxglove decodes
    them; fails with Foxglove's error per schema if any message does not decode."""
    files = [str(f) for f in B.bag_files(bag)]
    done = subprocess.run([*foxglove, *files], capture_output=True, text=True, timeout=120)
    lines = done.stdout.splitlines()
    assert lines and lines[-1].startswith('{"summary"'), f"decode_bag.mjs (exit {done.returncode}):\n{done.stderr}"
    summary = json.loads(lines[-1])["summary"]
    assert not summary["errors"] and done.returncode == 0, f"Foxglove failed to decode: {summary['errors']}"
    records = [json.loads(line) for line in lines[:-1]]
    assert len(records) == summary["messages"]
    by_key = {(r["topic"], r["sequence"]): r for r in records}
    assert len(by_key) == len(records), "two messages of one topic with the same sequence number"
    return by_key


def mismatch(ours, theirs, where: str = "message") -> str | None:
    """Where Foxglove's decoded value `theirs` (JSON: 64-bit integers as decimal strings, arrays as lists)
    differs from ours (mcap_ros2's message: fields as __slots__, uint8[] as bytes); None if nowhere."""
    if hasattr(ours, "__slots__"):
        fields = list(ours.__slots__)
        if not isinstance(theirs, dict) or sorted(theirs) != sorted(fields):
            return f"{where}: fields {sorted(theirs) if isinstance(theirs, dict) else theirs!r} != {sorted(fields)}"
        return next((m for f in fields if (m := mismatch(getattr(ours, f), theirs[f], f"{where}.{f}"))), None)
    if isinstance(ours, (bytes, bytearray, list, tuple)):
        if not isinstance(theirs, list) or len(theirs) != len(ours):
            return f"{where}: {len(ours)} items != {theirs!r:.200}"
        return next((m for i, (a, b) in enumerate(zip(ours, theirs)) if (m := mismatch(a, b, f"{where}[{i}]"))),
                    None)
    if isinstance(ours, int) and not isinstance(ours, bool) and isinstance(theirs, str):
        theirs = int(theirs)  # a 64-bit integer
    if isinstance(ours, bool) != isinstance(theirs, bool) or ours != theirs:
        return f"{where}: {theirs!r} != {ours!r}"
    return None


def check_every_message_matches(foxglove: list[str], bag) -> tuple[list, dict]:
    """Decodes the bag with Foxglove and with Python; asserts they hold the same messages (topic, type,
    sequence, log and publish time) with equal fields. Returns (Python's messages, Foxglove's records)."""
    theirs = foxglove_decode(foxglove, bag)
    ours = list(B.BagReader(bag))
    assert len(theirs) == len(ours) == B.inspect_bag(bag).message_count
    for m in ours:
        record = theirs[(m.topic, m.sequence)]
        assert (record["schema"], int(record["log_time"]), int(record["publish_time"])) == (
            m.type, m.log_time, m.publish_time), (m.topic, m.sequence)
        problem = mismatch(m.message, record["message"])
        assert problem is None, f"{m.topic} #{m.sequence}: {problem}"
    return ours, theirs


def test_foxglove_decodes_every_message_of_an_hcrl_run_bag(process, tmp_path, foxglove):
    ns = f"/fox_{uuid.uuid4().hex[:6]}"
    bag = tmp_path / "bag"
    run = process([sys.executable, "-u", "-m", "hcrl_ros.cli", "run", "--episodes", "2", "--learned",
                   "--image-rate", "2", "--namespace", ns, "--bag", str(bag), "--log-dir", str(tmp_path / "logs")],
                  name="hcrl-run")
    assert run.wait(240) == 0, run.output()

    ours, theirs = check_every_message_matches(foxglove, bag)
    counts = {t["topic_metadata"]["name"]: t["message_count"]
              for t in B.read_metadata(bag)["topics_with_message_count"]}
    recorded_2d = set(RECORDED_TOPICS) - set(CAMERA_TOPICS) - set(BATCH_TOPICS)  # 3D world, batched rounds
    assert {f"{ns}/{name}" for name in recorded_2d} <= set(counts), counts  # every topic, the view too
    assert counts[f"{ns}/view/image"] > 0, counts
    # rosbags, a reader of its own, decodes every message of the same bag to the same values
    from rosbags.highlevel import AnyReader
    with AnyReader([bag]) as reader:
        decoded = [(c.topic, reader.deserialize(raw, c.msgtype)) for c, _, raw in reader.messages()]
    assert len(decoded) == len(ours)

    def key(topic, msg):  # what identifies a message of the topic: its stamp and its content's essence
        essence = hashlib.sha256(bytes(msg.data)).hexdigest() if topic.endswith("view/image") else msg.episode
        return topic, msg.header.stamp.sec, msg.header.stamp.nanosec, essence
    assert sorted(key(t, m) for t, m in decoded) == sorted(key(m.topic, m.message) for m in ours)
    assert {t: sum(1 for r in theirs.values() if r["topic"] == t) for t in counts} == counts
    # a few fields read by their meaning, beside the field-by-field equality above
    observations = [r["message"] for r in theirs.values() if r["topic"] == f"{ns}/observation"]
    summaries = [r["message"] for r in theirs.values() if r["topic"] == f"{ns}/episode_summary"]
    assert len(summaries) >= 2
    for s in (s for s in summaries if not s["aborted"]):  # an aborted episode has no done observation
        last = max((o for o in observations if o["episode"] == s["episode"]), key=lambda o: o["step"])
        assert last["done"] and last["step"] == s["steps"] and last["success"] == s["success"]
    first = observations[0]
    assert len(first["grid"]) == first["channels"] * first["height"] * first["width"] == 1800
    assert first["header"]["frame_id"] == "hcrl_grid" and first["header"]["stamp"]["sec"] > 0
    actions = [r["message"] for r in theirs.values() if r["topic"] == f"{ns}/action"]
    assert all(len(a["probabilities"]) == 13 and a["probabilities"][a["action"]] == a["probability"]
               for a in actions)  # the learned subtask controller sends its distribution


def test_foxglove_decodes_the_batch_messages_of_a_batched_run(process, tmp_path, foxglove):
    """`hcrl run --batch 3`: every batch message (arrays, one element per episode) decodes in Foxglove as in
    Python, and its arrays split into the elements the episodes had."""
    from hcrl_ros.batches import BATCH_LAYOUTS

    ns = f"/fox_{uuid.uuid4().hex[:6]}"
    bag = tmp_path / "bag"
    run = process([sys.executable, "-u", "-m", "hcrl_ros.cli", "run", "--episodes", "4", "--batch", "3",
                   "--namespace", ns, "--bag", str(bag), "--log-dir", str(tmp_path / "logs")], name="hcrl-run")
    assert run.wait(240) == 0, run.output()
    ours, theirs = check_every_message_matches(foxglove, bag)
    batches = [r for r in theirs.values() if r["schema"] in BATCH_LAYOUTS]
    assert {r["topic"] for r in batches} == {f"{ns}/{name}" for name in BATCH_TOPICS}
    for r in batches:
        layout, msg = BATCH_LAYOUTS[r["schema"]], r["message"]
        assert all(len(msg[name]) == len(msg["episode"]) for name in layout.columns), r["topic"]
        if layout.flat == "grid":
            assert len(msg["grid"]) == len(msg["episode"]) * 1800 and msg["run_id"] and msg["world"] == "original"
    steps = {(e, s) for r in batches if r["topic"] == f"{ns}/action_batch"
             for e, s in zip(r["message"]["episode"], r["message"]["step"])}
    summaries = [r["message"] for r in theirs.values() if r["topic"] == f"{ns}/episode_summary"]
    assert len(summaries) == 4 and steps == {(s["episode"], k) for s in summaries for k in range(s["steps"])}


def test_foxglove_decodes_a_sensor_msgs_image_bag(tmp_path, foxglove):
    from rclpy.qos import qos_profile_sensor_data
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Image

    frames = []
    for i in range(3):  # 4 x 5 rgb8 frames, every byte known
        image = Image(height=4, width=5, encoding="rgb8", is_bigendian=0, step=15,
                      data=bytes((i * 60 + k) % 256 for k in range(60)))
        image.header.stamp.sec, image.header.stamp.nanosec = 1_700_000_000 + i, 500 + i
        image.header.frame_id = "hcrl_view"
        frames.append(image)
    bag = tmp_path / "images"
    with B.BagWriter(bag, compression="lz4") as writer:  # the recorder's other chunk compression
        writer.add_topic("/hcrl/view/image", "sensor_msgs/msg/Image", [B.qos_to_dict(qos_profile_sensor_data)])
        for i, image in enumerate(frames):
            writer.write("/hcrl/view/image", serialize_message(image), 1_700_000_000_000_000_000 + i)

    _, theirs = check_every_message_matches(foxglove, bag)
    for i, image in enumerate(frames):
        record = theirs[("/hcrl/view/image", i + 1)]
        assert record["schema"] == "sensor_msgs/msg/Image"
        assert int(record["publish_time"]) == (1_700_000_000 + i) * 10**9 + 500 + i  # the header stamp
        got = record["message"]
        assert (got["height"], got["width"], got["encoding"], got["step"]) == (4, 5, "rgb8", 15)
        assert bytes(got["data"]) == bytes(image.data) and got["header"]["frame_id"] == "hcrl_view"


def reference_episodes_3d(episodes: int, split: str, seed: int) -> list[dict]:
    """The first `episodes` episodes of BatchedWorld3D(1, split, seed), the env node's world, played in-process
    by the batched Near-Optimal expert: actions, rewards, success."""
    import numpy as np

    from hcrl_ros.world3d.experts import Expert3D
    from hcrl_ros.world3d.world import BatchedWorld3D, World3DConfig

    world = BatchedWorld3D(1, World3DConfig(split=split), seed)
    world.reset()
    expert, out, actions, rewards = Expert3D(world, near_optimal=True), [], [], []
    while len(out) < episodes:
        action = expert.act()
        _, reward, done, info = world.step(action)
        actions.append(int(action[0]))
        rewards.append(float(np.float32(reward[0])))
        if done[0]:
            out.append({"actions": actions, "rewards": rewards, "success": bool(info.success[0])})
            actions, rewards = [], []
    return out


@pytest.mark.slow  # ~40 s here; test_ros3d.py holds the fast checks of the same path
def test_hcrl_run_world_3d_episodes_camera_rate_and_bag_in_every_reader(process, tmp_path, foxglove, make_node):
    """`hcrl run --world 3d --episodes 3 --bag DIR` with the experts: every episode succeeds and is the batched
    world's own for the seed; camera/image_raw is seen by a best-effort subscriber (what `ros2 topic hz` uses)
    at the round rate; the bag decodes in Foxglove's stack, mcap_ros2 and rosbags alike, and `hcrl render
    --bag` draws it, while the offline trainer's reader says 3D episodes are not trainable."""
    import time

    import numpy as np
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image

    from hcrl_ros.bags.episodes import read_episodes
    from hcrl_ros.cli import main as hcrl

    ns = f"/fox3d_{uuid.uuid4().hex[:6]}"
    node = make_node("camera_hz", namespace=ns)
    arrivals = []
    node.create_subscription(Image, "camera/image_raw", lambda m: arrivals.append((time.monotonic(), m)),
                             qos_profile_sensor_data)
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    bag = tmp_path / "bag"
    run = process([sys.executable, "-u", "-m", "hcrl_ros.cli", "run", "--world", "3d", "--episodes", "3",
                   "--seed", "4", "--image-rate", "5", "--json", "--trajectory", "--namespace", ns, "--bag", str(bag),
                   "--log-dir", str(tmp_path / "logs")], name="hcrl-run-3d")
    deadline = time.monotonic() + 240
    while run.running() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    executor.shutdown()
    assert run.wait(10) == 0, run.output()
    result = json.loads(next(line for line in run.output().splitlines() if line.startswith("{")))
    got, expected = result["episodes"], reference_episodes_3d(3, "train", 4)
    assert [e["success"] for e in got] == [True] * 3 and not any(e["aborted"] for e in got)
    for e, ref in zip(got, expected):
        assert e["actions"] == ref["actions"] and np.float32(e["rewards"]).tolist() == ref["rewards"], e["episode"]
    assert any(r == np.float32(0.8) for e in got for r in np.float32(e["rewards"]))  # a green block transformed

    # the image topic, as image tools see it: 64 x 64 rgb8 frames of hcrl_camera at the rounds' rate
    assert len(arrivals) >= 10, f"{len(arrivals)} camera images received"
    rate = (len(arrivals) - 1) / (arrivals[-1][0] - arrivals[0][0])
    print(f"camera/image_raw: {len(arrivals)} images at {rate:.0f} Hz (rounds/s {result['rounds_per_s']})")
    image = arrivals[0][1]
    assert (image.height, image.width, image.encoding, image.header.frame_id, len(image.data)) == (
        64, 64, "rgb8", "hcrl_camera", 64 * 64 * 3)
    assert rate > 5

    ours, theirs = check_every_message_matches(foxglove, bag)  # Foxglove's stack == mcap_ros2, field by field
    counts = {t["topic_metadata"]["name"]: t["message_count"]
              for t in B.read_metadata(bag)["topics_with_message_count"]}
    steps = sum(e["steps"] for e in got)
    assert counts[f"{ns}/camera/image_raw"] == counts[f"{ns}/observation"] == steps + 3, counts
    assert counts[f"{ns}/view/image"] > 0, counts
    observations = [r["message"] for r in theirs.values() if r["topic"] == f"{ns}/observation"]
    first = observations[0]
    assert (first["world"], first["channels"], first["height"], first["width"], first["map_size"]) == (
        "3d", 9, 12, 12, 12)
    assert first["camera"]["encoding"] == "rgb8" and len(first["camera"]["data"]) == 64 * 64 * 3
    assert first["camera"]["header"] == first["header"] | {"frame_id": "hcrl_camera"}
    from rosbags.highlevel import AnyReader
    with AnyReader([bag]) as reader:
        decoded = [(c.topic, reader.deserialize(raw, c.msgtype)) for c, _, raw in reader.messages()]
    assert len(decoded) == len(ours)
    by_stamp = {(m.header.stamp.sec, m.header.stamp.nanosec): m for t, m in decoded if t == f"{ns}/observation"}
    for m in (m.message for m in ours if m.topic == f"{ns}/camera/image_raw"):
        obs = by_stamp[(m.header.stamp.sec, m.header.stamp.nanosec)]  # rosbags: the observation of that image
        assert bytes(obs.camera.data) == bytes(m.data) and obs.world == "3d"

    assert hcrl(["render", "--bag", str(bag), "--episode", "1", "--out", str(tmp_path / "ep1.gif")]) == 0
    episodes, report = read_episodes(bag)
    assert episodes == [] and report.skipped["world_3d"] == 3
