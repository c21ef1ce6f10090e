"""hcrl_ros.bags: bag layout (rosbag2 Jazzy + MCAP ros2 profile), independent readers (rosbags, mcap_ros2),
our tolerant streaming reader (truncated / unfinished files), inspect / info / repair. No DDS traffic here
except one type-hash lookup; the recorder and replay nodes are tested in test_recorder.py / test_replay.py.

`synthetic_episodes` (also used by those tests) makes the messages of a few lock-step episodes.
"""
from __future__ import annotations

import io
import json
import shutil
import warnings
from contextlib import redirect_stdout
from pathlib import Path

from typing import NamedTuple

import pytest
import yaml

from rclpy.serialization import serialize_message

import hcrl_msgs.msg as M
from hcrl_ros import bags as B
from hcrl_ros.bags import format as F
from hcrl_ros.protocol import instructions_digest
from hcrl_ros.ros.qos import TOPICS, resolve_topic

SEP = "=" * 80


# ------------------------------------------------------------------------------------------------ helpers
class Rec(NamedTuple):
    topic: str
    type: str
    msg: object
    log_time: int
    data: bytes  # serialized once: CDR padding bytes are not deterministic across serializations
    publish_time: int | None = None  # None: the writer's default (the header stamp)


SYNTHETIC_RUN = "5a5a5a5a5a5a5a5a"  # the run id of synthetic_episodes' env


def synthetic_episodes(episodes: int = 2, steps: int = 5, namespace: str = "/hcrl", t0: int = 1_700_000_000_000_000_000,
                       dt: int = 1_000_000, successes=(True,)) -> list[Rec]:
    """[Rec(topic, type name, message, log time ns, serialized)] of `episodes` lock-step episodes of `steps` steps:
    instructions, then per step observation -> termination -> subtask -> action, the last observation
    (done), and an episode summary. Header stamps are set (sec 1000 + episode, nanosec = a counter)."""
    out = []
    t = t0
    counter = 0

    def add(name, msg):
        nonlocal t, counter
        counter += 1
        msg.header.stamp.sec = 1000 + episode
        msg.header.stamp.nanosec = counter
        type_name = TOPICS[name][0]
        out.append(Rec(resolve_topic(name, namespace), type_name, msg, t, serialize_message(msg)))
        t += dt

    for episode in range(episodes):
        success = successes[episode % len(successes)]
        texts = ["Visit cow", "Pick up pig"]
        add("instructions", M.InstructionList(run_id=SYNTHETIC_RUN, episode=episode, split="train", kinds=[0, 1],
                                              objects=[0, 2], texts=texts, max_steps=steps + 10))
        digest = instructions_digest("train", [0, 1], [0, 2], texts, steps + 10)
        for step in range(steps + 1):
            done = step == steps
            obs = M.Observation(episode=episode, step=step, channels=18, height=10, width=10, map_size=10,
                                agent_row=step % 10, agent_col=episode % 10, reward=-0.1 if step else 0.0,
                                episode_return=-0.1 * step, done=done, success=done and success,
                                num_instructions=2, current_instruction=0,
                                current_instruction_text="Visit cow", run_id=SYNTHETIC_RUN,
                                instructions_digest=digest)
            grid = [0] * 1800
            grid[(step * 7) % 1800] = 1
            obs.grid = grid
            add("observation", obs)
            if done:
                break
            add("termination", M.Termination(episode=episode, step=step, in_force=step > 0, verb=0,
                                             verb_name="visit" if step else "", target=0,
                                             target_name="cow" if step else "", probability=0.25, terminated=False))
            add("subtask", M.SubtaskArguments(episode=episode, step=step, verb=0, verb_name="visit", target=0,
                                              target_name="cow", pointer=0, pointer_distribution=[1.0, 0.0],
                                              update=step == 0, update_probability=1.0, shift=0,
                                              instruction_text="Visit cow"))
            add("action", M.Action(episode=episode, step=step, action=step % 13, action_name="move_north",
                                   probability=1.0, probabilities=[1.0 / 13] * 13))
        add("episode_summary", M.EpisodeSummary(episode=episode, steps=steps, episode_return=-0.1 * steps,
                                                success=success, instructions_completed=2 if success else 1,
                                                num_instructions=2, split="train", seed=episode))
    return out


def write_bag(path: Path, messages, namespace: str = "/hcrl", **kwargs) -> Path:
    with B.BagWriter(path, custom_data={"hcrl_namespace": namespace}, **kwargs) as writer:
        for rec in messages:
            if rec.topic not in writer.topics:
                profile = TOPICS[rec.topic.rsplit("/", 1)[-1]][1]
                writer.add_topic(rec.topic, rec.type, [B.qos_to_dict(profile)])
            writer.write(rec.topic, rec.data, rec.log_time, rec.publish_time)
    return path


def check_episode_continuity(observations) -> dict[int, list[int]]:
    """{episode: steps} of decoded Observation messages; asserts each episode's steps are 0, 1, 2, ... with
    no gap and that only the last is done. An observation the env re-sent (the same step right again: its
    resend_period) is counted once."""
    by_episode: dict[int, list] = {}
    for m in observations:
        seen = by_episode.setdefault(m.episode, [])
        if seen and seen[-1].step == m.step:
            continue
        seen.append(m)
    for episode, obs in by_episode.items():
        steps = [o.step for o in obs]
        assert steps == list(range(len(steps))), f"episode {episode}: steps {steps}"
        assert not any(o.done for o in obs[:-1]), f"episode {episode}: done before its last observation"
    return {e: [o.step for o in obs] for e, obs in by_episode.items()}


# -------------------------------------------------------------------------------------------------- tests
def test_message_definition_matches_rosbag2_format_and_the_real_type_hash(make_node):
    text = B.message_definition("hcrl_msgs/msg/Observation")
    root = Path(F._msg_file("hcrl_msgs/msg/Observation")).read_text()
    assert text.startswith(root)
    # sorted, depth first, each once: sensor_msgs/Image (the camera field) brings Header and Time with it
    assert text.count(SEP) == 3
    for name in ("sensor_msgs/Image", "std_msgs/Header", "builtin_interfaces/Time"):
        assert f"\n{SEP}\nMSG: {name}\n" in text
    assert text.index("MSG: sensor_msgs/Image") < text.index("MSG: std_msgs/Header") < text.index(
        "MSG: builtin_interfaces/Time")
    assert B.starts_with_header(text)
    assert not B.starts_with_header(Path(F._msg_file("builtin_interfaces/msg/Time")).read_text())

    # rosbags computes the type hash from the stored text; it must be the one DDS announces for the type
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    node = make_node("hash_probe", namespace="/hcrl_hash_probe")
    for type_name in {t for t, _ in TOPICS.values()}:
        store = get_typestore(Stores.EMPTY)
        store.register(get_types_from_msg(B.message_definition(type_name), type_name))
        cls = getattr(M, type_name.rsplit("/", 1)[-1])
        topic = "/hcrl_hash_probe/" + type_name.rsplit("/", 1)[-1].lower()
        node.create_subscription(cls, topic, lambda _m: None, 1)
        real = str(node.get_subscriptions_info_by_topic(topic)[0].topic_type_hash)
        assert store.hash_rihs01(type_name) == real, type_name


def test_message_definition_is_the_text_rosbag2_writes(tmp_path):
    """rosbag2_cpp's LocalMessageDefinitionSource::get_full_text: a message's dependencies in sorted order, each
    spelled as its field spells it (an unqualified type: 'pkg/Type'), depth first, each once over the whole
    text, appended as '\\n', 80 '=', 'MSG: <name>' and its text, with no newline added."""
    def msg(type_name):
        return Path(F._msg_file(type_name)).read_text()

    header, time_ = msg("std_msgs/msg/Header"), msg("builtin_interfaces/msg/Time")
    assert B.message_definition("sensor_msgs/msg/Image") == (
        msg("sensor_msgs/msg/Image") + f"\n{SEP}\nMSG: std_msgs/Header\n" + header
        + f"\n{SEP}\nMSG: builtin_interfaces/Time\n" + time_)

    pkg = tmp_path / "demo_msgs" / "msg"
    pkg.mkdir(parents=True)
    outer = ("uint8 KIND=1  # constants and bounded strings name no dependency\nstring<=8 name\n"
             "Zeta[] zetas\nstd_msgs/Header header\ndemo_msgs/Alpha[<=3] alphas\n")
    (pkg / "Outer.msg").write_text(outer)
    (pkg / "Alpha.msg").write_text("Zeta zeta")  # no final newline: none is added
    (pkg / "Zeta.msg").write_text("builtin_interfaces/Time stamp\n")
    assert B.message_definition("demo_msgs/msg/Outer", search=[tmp_path]) == (
        outer + f"\n{SEP}\nMSG: demo_msgs/Alpha\n" + "Zeta zeta"
        + f"\n{SEP}\nMSG: demo_msgs/Zeta\n" + "builtin_interfaces/Time stamp\n"
        + f"\n{SEP}\nMSG: builtin_interfaces/Time\n" + time_
        + f"\n{SEP}\nMSG: std_msgs/Header\n" + header)


def test_qos_dicts_round_trip_and_old_formats():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy

    from hcrl_ros.ros.qos import LATCHED_QOS, ROUND_QOS, qos_profile_from_dict

    d = B.qos_to_dict(LATCHED_QOS)
    assert (d["history"], d["depth"], d["reliability"], d["durability"]) == ("keep_last", 1, "reliable",
                                                                             "transient_local")
    assert set(d) == {"history", "depth", "reliability", "durability", "deadline", "lifespan", "liveliness",
                      "liveliness_lease_duration", "avoid_ros_namespace_conventions"}
    back = qos_profile_from_dict(d)
    assert (back.history, back.depth, back.reliability, back.durability) == (
        HistoryPolicy.KEEP_LAST, 1, ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)
    # discovery reports history unknown / depth 0: playback uses keep_last(default_depth)
    unknown = dict(B.qos_to_dict(ROUND_QOS), history="unknown", depth=0, deadline=F.INFINITE_DURATION)
    prof = qos_profile_from_dict(unknown, default_depth=7)
    assert (prof.history, prof.depth, prof.durability) == (HistoryPolicy.KEEP_LAST, 7, DurabilityPolicy.VOLATILE)
    # channel metadata text <-> list, and rosbag2 v8 numeric policies
    text = B.dump_qos_profiles([d, unknown])
    assert B.parse_qos_profiles(text) == B.parse_qos_profiles([d, unknown])
    v8 = ("- history: 3\n  depth: 0\n  reliability: 1\n  durability: 1\n  deadline: {sec: 9223372036, nsec: "
          "854775807}\n  lifespan: {sec: 9223372036, nsec: 854775807}\n  liveliness: 1\n  "
          "liveliness_lease_duration: {sec: 9223372036, nsec: 854775807}\n  avoid_ros_namespace_conventions: false")
    (p,) = B.parse_qos_profiles(v8)
    assert (p["history"], p["reliability"], p["durability"], p["liveliness"]) == ("unknown", "reliable",
                                                                                  "transient_local", "automatic")


def test_header_stamp_of_serialized_messages():
    msg = M.Action(episode=3, step=4)
    msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 345
    assert B.header_stamp_ns(serialize_message(msg)) == 12_000_000_345
    assert B.header_stamp_ns(serialize_message(M.Action())) is None  # unset stamp
    assert B.header_stamp_ns(b"\x00\x01") is None


def test_bag_layout_and_every_message_decodes_with_rosbags_mcap_ros2_and_ours(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    messages = synthetic_episodes(episodes=3, steps=4, successes=(True, False))
    bag = write_bag(tmp_path / "run", messages, chunk_size=4096)
    counts = {}
    for topic, *_ in messages:
        counts[topic] = counts.get(topic, 0) + 1

    # metadata.yaml: rosbag2 Jazzy (version 9)
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "run_0.mcap"]
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap" and info["ros_distro"] == "jazzy"
    assert info["relative_file_paths"] == ["run_0.mcap"] and info["message_count"] == len(messages)
    assert info["starting_time"]["nanoseconds_since_epoch"] == messages[0][3]
    assert info["duration"]["nanoseconds"] == messages[-1][3] - messages[0][3]
    assert info["files"] == [{"path": "run_0.mcap", "starting_time": info["starting_time"],
                              "duration": info["duration"], "message_count": len(messages)}]
    assert info["custom_data"] == {"hcrl_complete": "true", "hcrl_namespace": "/hcrl"}
    meta_topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert {n: t["message_count"] for n, t in meta_topics.items()} == counts
    assert meta_topics["/hcrl/instructions"]["topic_metadata"]["offered_qos_profiles"][0]["durability"] == \
        "transient_local"

    # the MCAP file: ros2 profile, cdr channels, ros2msg schemas with full names, same QoS YAML
    with open(bag / "run_0.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(messages) and summary.statistics.chunk_count > 3
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            meta = meta_topics[channel.topic]["topic_metadata"]
            assert channel.message_encoding == "cdr" and schema.encoding == "ros2msg"
            assert schema.name == meta["type"] and schema.name.count("/") == 2
            assert schema.data.decode() == B.message_definition(schema.name)
            assert yaml.safe_load(channel.metadata["offered_qos_profiles"]) == meta["offered_qos_profiles"]
        names = [m.name for m in reader.iter_metadata()]
        assert names == ["rosbag2"]

    # rosbags, on the directory and on the bare file: every message, decoded, equal to what was written
    for path in (bag, bag / "run_0.mcap"):
        with AnyReader([path]) as reader:
            got = [(c.topic, reader.deserialize(raw, c.msgtype), t) for c, t, raw in reader.messages()]
        assert [(t, ts) for t, _, ts in got] == [(m[0], m[3]) for m in messages], path
        for (_, decoded, _), original in zip(got, (m.msg for m in messages)):
            assert decoded.episode == original.episode
            assert decoded.header.stamp.nanosec == original.header.stamp.nanosec
        obs = [d for t, d, _ in got if t.endswith("/observation")]
        originals = [m[2] for m in messages if m[0].endswith("/observation")]
        assert list(obs[1].grid) == list(originals[1].grid) and sum(obs[1].grid) == 1

    # mcap_ros2's decoder through mcap's reader
    with open(bag / "run_0.mcap", "rb") as f:
        decoded = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert len(decoded) == len(messages)
    assert [d.decoded_message.episode for d in decoded] == [m[2].episode for m in messages]

    # ours: bytes identical, decoded, log-time order, publish time = header stamp
    ours = list(B.BagReader(bag))
    assert [m.data for m in ours] == [m.data for m in messages]
    assert [m.log_time for m in ours] == [m[3] for m in messages]
    assert all(m.publish_time == (1000 + orig[2].episode) * 10**9 + orig[2].header.stamp.nanosec
               for m, orig in zip(ours, messages))
    check_episode_continuity([m.message for m in ours if m.topic == "/hcrl/observation"])
    assert [m.message.step for m in B.iter_messages(bag, ["action"])] == [0, 1, 2, 3] * 3


def test_truncated_or_unfinished_mcap_is_read_up_to_the_damage_with_a_warning(tmp_path):
    from mcap.stream_reader import StreamReader
    from mcap.records import Message

    messages = synthetic_episodes(episodes=4, steps=6)
    data = [m.data for m in messages]
    bag = write_bag(tmp_path / "full", messages, chunk_size=3000)
    full = (bag / "full_0.mcap").read_bytes()
    with open(bag / "full_0.mcap", "rb") as f:
        from mcap.reader import make_reader

        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) > 5
    chunk_messages = []
    with open(bag / "full_0.mcap", "rb") as f:
        from mcap.stream_reader import breakup_chunk
        from mcap.records import Chunk

        for record in StreamReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                chunk_messages.append(sum(isinstance(r, Message) for r in breakup_chunk(record)))

    # cuts: inside a chunk, just after a chunk, inside the summary, 1 byte off the end
    ends = [c.chunk_start_offset + c.chunk_length + c.message_index_length for c in chunks]
    cuts = [chunks[3].chunk_start_offset + 50, ends[2], ends[-1] + 40, len(full) - 1]
    for cut in cuts:
        damaged = tmp_path / f"cut_{cut}.mcap"
        damaged.write_bytes(full[:cut])
        with pytest.warns(B.BagDamageWarning, match="cut_"):
            reader = B.BagReader(damaged)
            got = list(reader)
        assert [m.data for m in got] == data[:len(got)], cut  # a prefix, in order, nothing invented
        whole = sum(1 for c, e in zip(chunks, ends) if c.chunk_start_offset + c.chunk_length <= cut)
        assert len(got) == sum(chunk_messages[:whole])  # every chunk that is entirely there
        if cut >= ends[-1]:
            assert len(got) == len(messages)  # only the summary is damaged
        else:
            assert len(got) > 0 and len(got) < len(messages)
        assert len(reader.problems) == 1 and not reader.complete[str(damaged)]
        with pytest.raises(B.BagDamageError):
            list(B.BagReader(damaged, on_damage="raise"))
        # info works on it too, and says so
        report = B.bag_report(damaged)
        assert not report["complete"] and report["warnings"] and report["message_count"] == len(got)

        # mcap's own stream reader, tolerant: the same messages up to the damage
        n = 0
        with open(damaged, "rb") as f:
            try:
                for record in StreamReader(f, validate_crcs=True).records:
                    n += isinstance(record, Message)
            except Exception:
                pass
        assert n == len(got)

    # a writer that never closed (what SIGKILL leaves): every flushed chunk is there
    writer = B.BagWriter(tmp_path / "open", chunk_size=10**9)
    for rec in messages[:30]:
        writer.add_topic(rec.topic, rec.type, [])
        writer.write(rec.topic, rec.data, rec.log_time)
    writer.flush()
    for rec in messages[30:40]:
        writer.add_topic(rec.topic, rec.type, [])
        writer.write(rec.topic, rec.data, rec.log_time)  # the chunk in progress: lost
    snapshot = tmp_path / "killed"
    shutil.copytree(tmp_path / "open", snapshot)
    writer.close()
    meta = B.read_metadata(snapshot)
    assert meta["custom_data"]["hcrl_complete"] == "false"
    with pytest.warns(B.BagDamageWarning, match="without a summary"):
        got = list(B.BagReader(snapshot))
    assert [m.data for m in got] == data[:30]


def test_many_files_merge_in_log_time_order_with_filters(tmp_path):
    a = synthetic_episodes(episodes=1, steps=3, namespace="/a", t0=1000, dt=10)
    b = synthetic_episodes(episodes=1, steps=3, namespace="/b", t0=1005, dt=10)
    write_bag(tmp_path / "a", a, namespace="/a")
    write_bag(tmp_path / "b", b, namespace="/b")
    shutil.copy(tmp_path / "b" / "b_0.mcap", tmp_path / "bare.mcap")
    got = list(B.BagReader([tmp_path / "a", tmp_path / "bare.mcap"], decode=False))
    assert [m.log_time for m in got] == sorted(m[3] for m in a + b)
    assert {m.topic.split("/")[1] for m in got} == {"a", "b"} and all(m.message is None for m in got)
    obs = list(B.iter_messages([tmp_path / "a", tmp_path / "b"], ["observation"], start=1020, end=1080))
    assert obs and all(m.topic.endswith("/observation") and 1020 <= m.log_time < 1080 for m in obs)
    assert list(B.iter_messages(tmp_path / "a", ["/a/action"]))[0].message.action_name == "move_north"


def test_hcrl_bag_info_text_and_json_on_dir_and_bare_mcap(tmp_path):
    from hcrl_ros.cli import main

    messages = synthetic_episodes(episodes=4, steps=3, namespace="/hcrl_x", successes=(True, False, True, True))
    bag = write_bag(tmp_path / "info", messages, namespace="/hcrl_x")

    def run(*argv):
        out = io.StringIO()
        with redirect_stdout(out):
            assert main(list(argv)) == 0
        return out.getvalue()

    report = json.loads(run("bag", "info", str(bag), "--json"))
    assert report["complete"] and report["episodes"] == 4 and report["successes"] == 3
    assert report["success_rate"] == 0.75 and report["steps"] == 12 and report["source"] == "episode_summary"
    assert report["namespace"] == "/hcrl_x" and report["message_count"] == len(messages)
    assert report["duration_s"] == pytest.approx((messages[-1][3] - messages[0][3]) / 1e9)
    topics = {t["name"]: t for t in report["topics"]}
    assert topics["/hcrl_x/observation"]["message_count"] == 16
    assert topics["/hcrl_x/observation"]["type"] == "hcrl_msgs/msg/Observation"
    assert topics["/hcrl_x/instructions"]["qos"] == "reliable/transient_local/keep_last(1)"

    text = run("bag", "info", str(bag / "info_0.mcap"))
    assert "mcap file" in text and "episodes:    4 finished" in text and "3/4 = 75.0 %" in text
    assert "/hcrl_x/episode_summary" in text and "INCOMPLETE" not in text

    # a fifth episode cut by a shutdown after its step-1 round, closed by the env's aborted summary: counted
    # apart, neither success nor failure; the offline reader skips it as aborted
    fifth = synthetic_episodes(episodes=5, steps=3, namespace="/hcrl_x")[len(messages):]
    cut = next(i for i, m in enumerate(fifth) if m.topic.endswith("/action") and m.msg.step == 1) + 1
    aborted = M.EpisodeSummary(episode=4, steps=1, episode_return=-0.1, aborted=True, abort_reason="shutdown",
                               num_instructions=2, split="train")
    summary_topic = "/hcrl_x/episode_summary"
    interrupted = messages + fifth[:cut] + [Rec(summary_topic, TOPICS["episode_summary"][0], aborted,
                                                fifth[cut].log_time, serialize_message(aborted))]
    bag = write_bag(tmp_path / "interrupted", interrupted, namespace="/hcrl_x")
    report = json.loads(run("bag", "info", str(bag), "--json"))
    assert (report["episodes"], report["aborted"], report["episodes_seen"]) == (4, 1, 5) and not report["warnings"]
    assert (report["successes"], report["success_rate"], report["steps"]) == (3, 0.75, 12)
    assert "episodes:    4 finished, 1 aborted (5 seen)" in run("bag", "info", str(bag))
    episodes, read = B.read_episodes(bag)
    assert len(episodes) == 4 and read.skipped == {"aborted": 1} and not read.damage
    assert read.details == [(str(bag), 4, "aborted", "aborted at step 1: shutdown")]

    # without summaries: counted from the observations
    only_obs = [m for m in messages if m[0].endswith("/observation")]
    report = B.bag_report(write_bag(tmp_path / "obs", only_obs, namespace="/hcrl_x"))
    assert (report["source"], report["episodes"], report["successes"], report["steps"]) == ("observation", 4, 3, 12)


def test_repair_makes_a_killed_bag_readable_by_rosbags(tmp_path):
    from rosbags.highlevel import AnyReader

    messages = synthetic_episodes(episodes=2, steps=5)
    bag = write_bag(tmp_path / "bag", messages, chunk_size=2000)
    mcap = bag / "bag_0.mcap"
    full = mcap.read_bytes()
    mcap.write_bytes(full[: len(full) // 2])
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    meta["rosbag2_bagfile_information"]["custom_data"]["hcrl_complete"] = "false"
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", B.BagDamageWarning)
        readable = len(list(B.BagReader(bag)))
        result = B.repair_bag(bag)
    assert result["messages"] == readable > 0 and result["problems"]
    assert (bag / "bag_0.mcap.damaged").exists()
    summary = B.inspect_bag(bag)
    assert summary.complete and summary.message_count == readable and not summary.problems
    with AnyReader([bag]) as reader:
        assert sum(1 for _ in reader.messages()) == readable


def test_iter_episodes_groups_each_episode_and_flags_cut_ones(tmp_path):
    messages = synthetic_episodes(episodes=3, steps=4, successes=(True, False))
    bag = write_bag(tmp_path / "ep", messages)
    episodes = list(B.iter_episodes(bag))
    assert [e.episode for e in episodes] == [0, 1, 2] and all(e.complete for e in episodes)
    assert [e.summary.success for e in episodes] == [True, False, True]
    e = episodes[1]
    assert e.steps == [0, 1, 2, 3, 4] and sorted(e.actions) == [0, 1, 2, 3]
    assert e.bound_instructions()[0].texts == ["Visit cow", "Pick up pig"] and len(e.observations[0].grid) == 1800
    # cut in the middle of the last episode: it comes last, without summary, not complete
    cut = write_bag(tmp_path / "cut", messages[:-5])
    episodes = list(B.iter_episodes(cut))
    assert [e.complete for e in episodes] == [True, True, False] and episodes[-1].summary is None
    # the summary received before the episode's last observation: still one complete episode
    swapped = list(messages)
    i = next(i for i, m in enumerate(swapped) if m.topic.endswith("/episode_summary"))
    swapped[i - 1], swapped[i] = swapped[i], swapped[i - 1]
    swapped = [m._replace(log_time=messages[k].log_time) for k, m in enumerate(swapped)]
    assert [e.complete for e in B.iter_episodes(write_bag(tmp_path / "swapped", swapped))] == [True] * 3
    # the last action received after the next episode's instructions and first observation
    late = list(messages)
    i = next(i for i, m in enumerate(late) if m.topic.endswith("/action") and m.msg.episode == 0 and m.msg.step == 3)
    action = late.pop(i)
    j = next(j for j, m in enumerate(late) if m.topic.endswith("/observation") and m.msg.episode == 1)
    late.insert(j + 1, action)
    late = [m._replace(log_time=messages[k].log_time) for k, m in enumerate(late)]
    assert [e.complete for e in B.iter_episodes(write_bag(tmp_path / "late", late))] == [True] * 3
    # a re-sent observation and action (same step again) are kept once
    resent = list(messages)
    k = next(i for i, m in enumerate(resent) if m.topic.endswith("/observation") and m.msg.step == 2)
    resent[k + 1:k + 1] = [resent[k], resent[k + 1]]  # observation 2 again, then its termination again
    resent = [m._replace(log_time=messages[0].log_time + i) for i, m in enumerate(resent)]
    episodes = list(B.iter_episodes(write_bag(tmp_path / "resent", resent)))
    assert [e.complete for e in episodes] == [True] * 3 and episodes[0].duplicates == 2
    assert B.bag_report(tmp_path / "resent")["observation_steps"] == 12
    # a gap in the steps is not complete
    gap = write_bag(tmp_path / "gap", [m for m in messages if not (m.topic.endswith("/observation")
                                                                  and m.msg.episode == 0 and m.msg.step == 2)])
    assert [e.complete for e in B.iter_episodes(gap)] == [False, True, True]


def test_reader_takes_the_list_the_observations_name_and_counts_the_others(tmp_path):
    """Anyone can publish on `instructions`: a bag holding spoofed lists (another list with the env's run id,
    another run id, one for a far episode, one for an episode already handed out) still gives the episodes
    with the env's lists; the others are counted, and an episode with only spoofed lists is skipped."""
    messages = synthetic_episodes(episodes=4, steps=3)
    by_episode = {m.msg.episode: k for k, m in reversed(list(enumerate(messages))) if m.topic.endswith("/instructions")}

    def spoof(episode, run_id=SYNTHETIC_RUN, texts=("Visit pig",), kinds=(0,), objects=(2,)):
        msg = M.InstructionList(run_id=run_id, episode=episode, split="train", kinds=list(kinds),
                                objects=list(objects), texts=list(texts), max_steps=13)
        return Rec(resolve_topic("instructions"), TOPICS["instructions"][0], msg, 0, serialize_message(msg))

    spoofed = list(messages)
    spoofed.insert(by_episode[1], spoof(1))                          # before the env's, same run id
    spoofed.insert(by_episode[1] + 2, spoof(1, "0000000000000000"))  # after it, another run id
    spoofed.insert(by_episode[1] + 3, spoof(99))                     # a far episode: must not end episode 1
    spoofed.insert(by_episode[2] + 5, spoof(0))  # after observation (2, 0): episode 0 handed out, so it is late
    spoofed = [m._replace(log_time=messages[0].log_time + i) for i, m in enumerate(spoofed)]
    episodes, report = B.read_episodes(write_bag(tmp_path / "spoofed", spoofed))
    assert [e.episode for e in episodes] == [0, 1, 2, 3]
    assert all(e.instruction_texts == ("Visit cow", "Pick up pig") for e in episodes)
    assert report.mismatched_lists == 2 and report.late == 1
    assert dict(report.skipped) == {"not_recorded": 1}  # episode 99: a list only
    assert "2 instruction lists not the episode's dropped" in report.line()
    # the env's list of episode 2 lost, a spoofed one there: the episode is skipped, not trained on
    lost = [m for k, m in enumerate(messages) if k != by_episode[2]]
    lost.insert(by_episode[2], spoof(2))
    lost = [m._replace(log_time=messages[0].log_time + i) for i, m in enumerate(lost)]
    episodes, report = B.read_episodes(write_bag(tmp_path / "lost", lost))
    assert [e.episode for e in episodes] == [0, 1, 3] and dict(report.skipped) == {"missing_instructions": 1}
    assert "(1 other list(s) of the episode)" in report.details[0][3] and report.mismatched_lists == 1


def test_answers_resent_late_by_a_reliable_writer_take_their_place_by_publish_time(tmp_path):
    """A writer that matched the recorder's reader before the reader matched it resends its first samples once
    the reader catches up: they come after later episodes' observations, with their own publish times. Up to
    REORDER_WINDOW_NS late they are grouped in their episode again; later than that they are dropped and
    counted, as any message that comes after its episode was handed out."""
    from hcrl_ros.bags.episodes import REORDER_WINDOW_NS

    def resent_late(dt):
        messages = synthetic_episodes(episodes=4, steps=3, dt=dt)
        messages = [m._replace(publish_time=m.log_time) for m in messages]
        first = [m for m in messages if m.topic.endswith("/subtask") and m.msg.episode == 0]
        rest = [m for m in messages if not (m.topic.endswith("/subtask") and m.msg.episode == 0)]
        at = next(k for k, m in enumerate(rest) if m.topic.endswith("/observation") and m.msg.episode == 3)
        caught_up = rest[at].log_time
        late = [m._replace(log_time=caught_up + k) for k, m in enumerate(first, 1)]
        return rest[:at + 1] + late + [m._replace(log_time=m.log_time + 10) for m in rest[at + 1:]], caught_up

    messages, caught_up = resent_late(dt=10_000_000)  # 10 ms a message: the first answer ~0.5 s late
    assert caught_up - messages[0].log_time < REORDER_WINDOW_NS
    episodes, report = B.read_episodes(write_bag(tmp_path / "resent", messages))
    assert [e.episode for e in episodes] == [0, 1, 2, 3] and report.late == 0 and not report.skipped
    assert episodes[0].subtasks.tolist() == [[0, 0]] * 3
    messages, caught_up = resent_late(dt=200_000_000)  # 200 ms a message: ~10 s late
    assert caught_up - messages[0].log_time > REORDER_WINDOW_NS
    episodes, report = B.read_episodes(write_bag(tmp_path / "too_late", messages))
    assert [e.episode for e in episodes] == [1, 2, 3] and report.late == 3
    assert dict(report.skipped) == {"missing_subtask": 1}


def test_a_summary_that_reaches_the_recorder_episodes_late_still_counts(tmp_path):
    """A recorder whose episode_summary subscription matched late receives the env's earlier summaries
    (transient_local) after later episodes' observations: `hcrl bag info` still counts that episode's end,
    and the offline reader still gives the episode (without its summary), nothing counted as lost."""
    messages = synthetic_episodes(episodes=4, steps=3)
    first = next(k for k, m in enumerate(messages) if m.topic.endswith("/episode_summary"))
    summary = messages.pop(first)
    at = next(k for k, m in enumerate(messages) if m.topic.endswith("/observation") and m.msg.episode == 3)
    messages.insert(at + 1, summary)  # after observation (3, 0): episode 0 was handed out long before
    messages = [m._replace(log_time=messages[0].log_time + i) for i, m in enumerate(messages)]
    bag = write_bag(tmp_path / "late_summary", messages)
    grouping = B.EpisodeGrouping(bag)
    groups = list(grouping)
    assert [g.episode for g in groups] == [0, 1, 2, 3] and groups[0].summary is None
    assert [(int(s.episode), int(s.steps)) for _, s in grouping.late_summaries] == [(0, 3)] and grouping.late == 0
    report = B.bag_report(bag)
    assert report["episodes"] == 4 and report["aborted"] == 0
    episodes, read = B.read_episodes(bag)
    assert [e.episode for e in episodes] == [0, 1, 2, 3] and read.late == 0 and not read.skipped
