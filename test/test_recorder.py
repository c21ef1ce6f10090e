"""The recorder node as a process, over real DDS: SIGINT -> a complete bag that rosbags and mcap_ros2 read;
SIGKILL -> a bag readable up to its last flushed chunk; with the real system (`hcrl run --bag`) every
episode's observations are consecutive steps, and a SIGINT under CPU load loses no round and closes the
interrupted episode."""
from __future__ import annotations

import json
import os
import re
import signal
import sys
import time
import uuid
import warnings

import pytest

import hcrl_msgs.msg as M
from hcrl_ros import bags as B
from hcrl_ros.ros.qos import TOPICS, wait_for_subscribers, wait_until

from test_bag import check_episode_continuity, synthetic_episodes


def _namespace(prefix: str) -> str:
    return f"/{prefix}_{uuid.uuid4().hex[:6]}"


def _start_recorder(process, ns, bag, *extra):
    rec = process.python("-m", "hcrl_ros.ros.recorder_node", "--ros-args", "-r", f"__ns:={ns}",
                         "-p", f"bag_path:={bag}", "-p", "flush_period:=0.1", "-p", "metadata_period:=0.1",
                         *extra, name="recorder")
    rec.wait_for_output(r"recorder: recording to", timeout=30)
    return rec


def _publishers(node):
    pubs = {}
    for name, (type_name, profile) in TOPICS.items():
        cls = getattr(M, type_name.rsplit("/", 1)[-1])
        pubs[node.resolve_topic_name(name)] = node.create_publisher(cls, name, profile)
    return pubs


def _by_topic(messages) -> dict:
    """{topic: [message, ...]} decoded with rclpy (DDS may pad the CDR bytes: compare messages, not bytes)."""
    from rclpy.serialization import deserialize_message

    out = {}
    for m in messages:
        cls = getattr(M, m.type.rsplit("/", 1)[-1])
        out.setdefault(m.topic, []).append(deserialize_message(m.data, cls))
    return out


def _flushed_count(bag) -> int:
    meta = B.read_metadata(bag)
    return meta["message_count"] if meta else -1


def test_sigint_finishes_a_complete_bag_that_independent_readers_decode(process, make_node, tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    ns = _namespace("rec_int")
    bag = tmp_path / "bag"
    messages = synthetic_episodes(episodes=3, steps=4, namespace=ns, successes=(True, False))
    node = make_node("test_publisher", namespace=ns)
    pubs = _publishers(node)
    # the first instruction list goes out before the recorder exists: it must still get it (latched)
    first = messages[0]
    assert first.topic.endswith("/instructions")
    pubs[first.topic].publish(first.data)

    rec = _start_recorder(process, ns, bag)
    for topic, pub in pubs.items():
        assert wait_for_subscribers(pub, 1, timeout=20), topic
    # (before the next instruction list replaces it in the publisher's keep_last(1) history)
    assert wait_until(lambda: _flushed_count(bag) == 1, timeout=20), "the latched message was not recorded"
    for m in messages[1:]:
        pubs[m.topic].publish(m.data)
    assert wait_until(lambda: _flushed_count(bag) == len(messages), timeout=20), _flushed_count(bag)
    rec.interrupt()
    assert rec.wait(20) == 0, rec.output()
    assert f"wrote {len(messages)} messages" in rec.output()

    # complete: summary section, final metadata.yaml with the counts
    summary = B.inspect_bag(bag)
    assert summary.complete and not summary.problems and summary.namespace == ns
    meta = B.read_metadata(bag)
    assert meta["custom_data"]["hcrl_complete"] == "true" and meta["message_count"] == len(messages)
    counts = {}
    for m in messages:
        counts[m.topic] = counts.get(m.topic, 0) + 1
    assert {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]} == counts
    with open(bag / "bag_0.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == len(messages)

    # what the recorder learnt from discovery: offered QoS and the type hash
    for name, topic_meta in ((t["topic_metadata"]["name"], t["topic_metadata"])
                             for t in meta["topics_with_message_count"]):
        (offered,) = topic_meta["offered_qos_profiles"]
        expected = TOPICS[name.rsplit("/", 1)[-1]][1]
        assert offered["reliability"] == "reliable"
        assert offered["durability"] == expected.durability.name.lower()
        real_hash = str(node.get_publishers_info_by_topic(name)[0].topic_type_hash)
        assert topic_meta["type_description_hash"] == real_hash

    # our reader: every message as published, per topic in publish order, log time = receive time
    ours = list(B.BagReader(bag))
    assert _by_topic(ours) == _by_topic(messages)
    logs = [m.log_time for m in ours]
    assert logs == sorted(logs) and abs(logs[0] / 1e9 - time.time()) < 120
    assert all(m.publish_time == (1000 + m.message.episode) * 10**9 + m.message.header.stamp.nanosec for m in ours)
    check_episode_continuity([m.message for m in ours if m.topic.endswith("/observation")])

    # rosbags (directory and bare file) and mcap_ros2 decode every message
    for path in (bag, bag / "bag_0.mcap"):
        with AnyReader([path]) as reader:
            decoded = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()]
        assert len(decoded) == len(messages)
    with open(bag / "bag_0.mcap", "rb") as f:
        assert sum(1 for _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()) == \
            len(messages)


def test_after_sigint_the_recorder_records_until_nothing_more_comes(process, make_node, tmp_path):
    """Messages published after the recorder's SIGINT (a launch file's Ctrl-C reaches every node at once, and
    the env's summary of the interrupted episode comes then) are in the bag: it records until drain_quiet
    (0.5 s) passes without a message."""
    ns = _namespace("rec_drain")
    bag = tmp_path / "bag"
    messages = synthetic_episodes(episodes=2, steps=3, namespace=ns)
    node = make_node("test_publisher", namespace=ns)
    pubs = _publishers(node)
    rec = _start_recorder(process, ns, bag)
    for topic, pub in pubs.items():
        assert wait_for_subscribers(pub, 1, timeout=20), topic
    pubs[messages[0].topic].publish(messages[0].data)  # (the latched list, before the next one replaces it)
    assert wait_until(lambda: _flushed_count(bag) == 1, timeout=20)
    half = len(messages) // 2
    for m in messages[1:half]:
        pubs[m.topic].publish(m.data)
    assert wait_until(lambda: _flushed_count(bag) == half, timeout=20), _flushed_count(bag)
    rec.interrupt()
    time.sleep(0.3)
    for m in messages[half:]:  # 0.1 s apart: never 0.5 s quiet
        pubs[m.topic].publish(m.data)
        time.sleep(0.1)
    assert rec.wait(30) == 0, rec.output()
    after = int(re.search(r"took (\d+) messages after the stop signal", rec.output()).group(1))
    assert 1 <= after <= len(messages) - half and "until nothing more for 0.5 s" in rec.output(), rec.output()
    assert _by_topic(B.BagReader(bag)) == _by_topic(messages)


def test_a_bad_drain_parameter_is_refused_in_one_line_before_any_bag_is_made(process, tmp_path):
    bag = tmp_path / "bag"
    rec = process.python("-m", "hcrl_ros.ros.recorder_node", "--ros-args", "-p", f"bag_path:={bag}",
                         "-p", "drain_quiet:=-0.5", name="recorder")
    assert rec.wait(30) == 2
    assert rec.output().strip() == "error: parameter drain_quiet: -0.5 is not allowed: must be >= 0"
    assert not bag.exists()


def test_sigkill_leaves_a_bag_readable_up_to_the_last_flushed_chunk(process, make_node, tmp_path):
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    ns = _namespace("rec_kill")
    bag = tmp_path / "bag"
    messages = synthetic_episodes(episodes=4, steps=5, namespace=ns)
    node = make_node("test_publisher", namespace=ns)
    pubs = _publishers(node)
    rec = _start_recorder(process, ns, bag)
    for topic, pub in pubs.items():
        assert wait_for_subscribers(pub, 1, timeout=20), topic
    half = len(messages) // 2
    # the first (latched, keep_last(1)) instruction list must reach the recorder before the next replaces it
    pubs[messages[0].topic].publish(messages[0].data)
    assert wait_until(lambda: _flushed_count(bag) == 1, timeout=20)
    for m in messages[1:half]:
        pubs[m.topic].publish(m.data)
    assert wait_until(lambda: _flushed_count(bag) == half, timeout=20), _flushed_count(bag)
    for m in messages[half:]:
        pubs[m.topic].publish(m.data)
    os.killpg(rec.pgid, signal.SIGKILL)
    assert rec.wait(10) == -signal.SIGKILL

    meta = B.read_metadata(bag)  # written while recording: there, but not final
    assert meta and meta["custom_data"]["hcrl_complete"] == "false" and meta["message_count"] >= half
    with pytest.warns(B.BagDamageWarning, match="without a summary|damaged or truncated"):
        reader = B.BagReader(bag)
        got = list(reader)
    assert len(got) >= half and not reader.complete[str(bag / "bag_0.mcap")]
    expected, mine = _by_topic(messages), _by_topic(got)
    for topic in expected:  # per topic, a prefix of what was published
        assert mine.get(topic, []) == expected[topic][:len(mine.get(topic, []))]
    # mcap's stream reader in a tolerant loop: the same messages
    n = 0
    with open(bag / "bag_0.mcap", "rb") as f:
        try:
            for record in StreamReader(f).records:
                n += isinstance(record, Message)
        except Exception:
            pass
    assert n == len(got)
    # info copes and says it is incomplete; repair makes it a complete bag
    report = B.bag_report(bag)
    assert not report["complete"] and report["message_count"] == len(got) and report["warnings"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", B.BagDamageWarning)
        assert B.repair_bag(bag)["messages"] == len(got)
    assert B.inspect_bag(bag).complete


def test_hcrl_run_bag_has_every_episode_as_consecutive_steps(process, tmp_path):
    from importlib.util import find_spec

    if find_spec("hcrl_ros.ros.run") is None or find_spec("hcrl_ros.ros.env_node") is None:
        pytest.skip("the system nodes (hcrl run) are not there yet")
    from rosbags.highlevel import AnyReader

    ns = _namespace("rec_run")
    bag = tmp_path / "bag"
    run = process([sys.executable, "-u", "-m", "hcrl_ros.cli", "run", "--episodes", "3", "--namespace", ns,
                   "--bag", str(bag), "--log-dir", str(tmp_path / "logs"), "--json"], name="hcrl-run")
    assert run.wait(120) == 0, run.output()
    result = json.loads(next(line for line in run.output().splitlines() if line.startswith("{")))

    summary = B.inspect_bag(bag)
    assert summary.complete and not summary.problems, summary.problems
    msgs = list(B.BagReader(bag))
    obs = [m.message for m in msgs if m.topic == f"{ns}/observation"]
    steps = check_episode_continuity(obs)
    finished = [m.message for m in msgs if m.topic == f"{ns}/episode_summary"]
    assert len(finished) >= 3 and len(steps) >= 3
    for s in finished:  # a finished episode: observations 0..steps, the last one done
        assert steps[s.episode] == list(range(s.steps + 1)), (s.episode, s.steps, steps[s.episode][-3:])
        last = obs[[i for i, o in enumerate(obs) if o.episode == s.episode][-1]]
        assert last.done and last.success == s.success
    # each observation that was acted on has its termination, subtask and action, step for step (a re-sent
    # observation -- the env's resend_period -- and its repeated answers count once)
    episodes = {e.episode: e for e in B.iter_episodes(bag) if e.observations}
    for s in finished:
        assert episodes[s.episode].complete, s.episode
    with AnyReader([bag]) as reader:
        assert sum(1 for c, _, raw in reader.messages() if reader.deserialize(raw, c.msgtype)) == len(msgs)
    report = B.bag_report(bag)
    assert report["episodes"] == len(finished) and report["source"] == "episode_summary"
    assert len([e for e in B.iter_episodes(bag) if e.summary is not None]) == len(finished)
    assert result["completed_episodes"] <= report["episodes"]


def test_sigint_under_load_leaves_every_round_complete_and_the_interrupted_episode_aborted(process, tmp_path):
    """`hcrl run --bag` beside two CPU-bound processes (on this 2-core machine the nodes get a fraction of a
    core), SIGINT mid-episode: in the bag every round has its observation, termination, subtask and action,
    except at most the last one, and the interrupted episode has its aborted summary (reason "shutdown"),
    which hcrl run reports and the readers count as aborted."""
    busy = [process.python("-c", "while True: pass", name=f"busy{k}") for k in range(2)]
    ns = _namespace("rec_load")
    bag = tmp_path / "bag"
    run = process([sys.executable, "-u", "-m", "hcrl_ros.cli", "run", "--episodes", "1000", "--namespace", ns,
                   "--bag", str(bag), "--log-dir", str(tmp_path / "logs"), "--json", "--progress"], name="hcrl-run")
    run.wait_for_output(r"episode 0: return", timeout=150)
    time.sleep(0.5)  # into episode 1 (20-60 steps; a few rounds per 0.1 s here)
    os.kill(run.pid, signal.SIGINT)
    assert run.wait(120) == 130, run.output()[-3000:]
    for proc in busy:
        proc.stop()
    result = json.loads(next(line for line in run.output().splitlines() if line.startswith("{")))

    parts = {"observation": {}, "termination": set(), "subtask": set(), "action": set()}
    summaries = {}
    for m in B.BagReader(bag, on_damage="raise"):
        part = m.topic.rsplit("/", 1)[-1]
        key = (m.message.episode, m.message.step) if part in parts else None
        if part == "observation":
            parts[part][key] = m.message
        elif part in parts:
            parts[part].add(key)
        elif part == "episode_summary":
            summaries[m.message.episode] = m.message
    done = {key for key, obs in parts["observation"].items() if obs.done}  # (no round answers these)
    rounds = (set(parts["observation"]) - done).union(*(parts[p] for p in ("termination", "subtask", "action")))
    last = max(rounds)
    assert not rounds & done
    for part in parts:
        assert rounds - set(parts[part]) <= {last}, (part, sorted(rounds - set(parts[part]))[:5], last)
    interrupted = summaries[last[0]]
    assert interrupted.aborted and interrupted.abort_reason == "shutdown" and interrupted.steps == last[1]
    assert not any(s.aborted for e, s in summaries.items() if e != last[0])
    assert set(summaries) == {e for e, _ in parts["observation"]}

    assert result["interrupted"] and result["episodes"][-1]["episode"] == last[0]
    assert result["episodes"][-1]["abort_reason"] == "shutdown" and result["aborted_episodes"] == 1
    assert "took" in (tmp_path / "logs" / "recorder.log").read_text()
    report = B.bag_report(bag)
    assert report["complete"] and not report["warnings"] and report["aborted"] == 1
    assert report["episodes"] == len(summaries) - 1
    episodes, read = B.read_episodes(bag)
    assert len(episodes) == report["episodes"] and read.skipped == {"aborted": 1}, read.line()
