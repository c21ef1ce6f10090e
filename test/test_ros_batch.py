"""The batched rounds (the env's batch > 1, docs/design.md §2 "Batched rounds"): B episodes through the real
nodes give the episodes the same seed gives in-process on BatchedWorld(B); each node under a batch with a bad
element answers the others and counts the bad one; a row without an action is aborted alone.
"""
from __future__ import annotations

import json
import sys

import numpy as np
import pytest

import hcrl_msgs.msg as M
from hcrl_ros import protocol as P
from hcrl_ros.batches import ACTION_BATCH, OBSERVATION_BATCH, SUBTASK_BATCH, TERMINATION_BATCH
from hcrl_ros.ros import convert as C
from hcrl_ros.ros.bench_nodes import reference_episodes
from hcrl_ros.ros.qos import (
    ACTION_BATCH_TOPIC, EPISODE_SUMMARY_TOPIC, INSTRUCTIONS_TOPIC, LATCHED_QOS, LATCHED_READER_QOS,
    OBSERVATION_BATCH_TOPIC, ROUND_QOS, SUBTASK_BATCH_TOPIC, SUMMARY_QOS, TERMINATION_BATCH_TOPIC, wait_until,
)
from hcrl_ros.world.experts import subtask_expert
from hcrl_ros.world.world import BatchedWorld, WorldConfig

from test_ros_protocol import RUN, _overrides, harness  # noqa: F401  (the fixture)

NS = "/hcrl_batch"


def _run(process, tmp_path, *args):
    run = process([sys.executable, "-u", "-m", "hcrl_ros.cli", "run", "--json", "--namespace", NS,
                   "--log-dir", str(tmp_path / "logs"), *args], name="hcrl-run-batch")
    assert run.wait(180) == 0, run.output()
    return json.loads(next(line for line in run.output().splitlines() if line.startswith("{")))


def test_batched_nodes_give_the_in_process_batched_episodes_and_their_bag_splits_back(process, tmp_path):
    from rosbags.highlevel import AnyReader

    from hcrl_ros.bags import EpisodeReader
    from hcrl_ros.training.offline_core import read_dataset
    from hcrl_ros.training.offline_subtask import SubtaskDataset

    episodes, batch, seed = 10, 4, 2
    bag = tmp_path / "bag"
    result = _run(process, tmp_path, "--batch", str(batch), "--episodes", str(episodes), "--seed", str(seed),
                  "--bag", str(bag))
    got = sorted(result["episodes"], key=lambda e: e["episode"])
    expected = reference_episodes(episodes, seed=seed, batch=batch)
    assert [e["episode"] for e in got] == list(range(episodes)) and not any(e["aborted"] for e in got)
    for e, ref in zip(got, expected):
        assert e["steps"] == ref["steps"], f"episode {e['episode']}"
        assert e["episode_return"] == pytest.approx(ref["episode_return"], abs=1e-4)
        assert (e["success"], e["instructions_completed"]) == (ref["success"], ref["instructions_completed"])
    assert len({e["steps"] for e in got}) > 3  # the episodes differ: rows ended and restarted at different steps

    # the bag splits back into the same episodes: every action and reward the env applied
    reader = EpisodeReader([bag])
    read = sorted(reader, key=lambda ep: ep.episode)
    assert reader.report.skipped_total == 0 and [ep.episode for ep in read] == list(range(episodes))
    for ep, ref in zip(read, expected):
        assert ep.actions.tolist() == ref["actions"], f"episode {ep.episode}"
        assert np.array_equal(ep.rewards, np.float32(ref["rewards"])) and ep.success == ref["success"]
        assert len(ep.observations) == ref["steps"] + 1
    # rosbags (a reader of its own) decodes every batch message: one element per episode and step (the
    # observations' terminal elements aside), its grids end to end
    keys = set()
    with AnyReader([bag]) as r:
        for c, _, raw in r.messages():
            if c.topic.endswith("_batch"):
                msg = r.deserialize(raw, c.msgtype)
                awaiting = ~np.asarray(msg.done, bool) if c.topic.endswith("observation_batch") else None
                if awaiting is not None:
                    assert msg.grid.size == len(msg.episode) * C.GRID_CELLS
                keys |= {(c.topic.rsplit("/", 1)[-1], int(e), int(s)) for k, (e, s)
                         in enumerate(zip(msg.episode, msg.step)) if awaiting is None or awaiting[k]}
    for topic in ("observation_batch", "termination_batch", "subtask_batch", "action_batch"):
        assert {(e, s) for t, e, s in keys if t == topic} == {(e, s) for e, ref in enumerate(expected)
                                                              for s in range(ref["steps"])}, topic
    # `hcrl render --bag` draws one of them from its observations, `hcrl bag info` counts them
    from hcrl_ros.bags import bag_report
    from hcrl_ros.commands.render_commands import bag_episode

    frames, _ = bag_episode(str(bag), 3)
    assert len(frames) == expected[3]["steps"] + 1
    report = bag_report(bag)
    assert report["episodes"] == report["episodes_seen"] == episodes and report["observation_steps"] == sum(
        ref["steps"] for ref in expected)
    # and the offline trainer's reader takes them as steps
    dataset, report = read_dataset([bag], SubtaskDataset("all"))
    assert report.episodes == dataset.episodes == episodes
    assert dataset.recorded_steps == sum(ref["steps"] for ref in expected)


# ---------------------------------------------------------------- each node under a crafted batch
def _batch_world(n=3, seed=2):
    world = BatchedWorld(n, WorldConfig(split="train"), seed)
    world.reset()
    return world


def _lists(world, episodes):
    out = []
    for i, e in enumerate(episodes):
        instr = world.instruction_list(i)
        out.append(C.instruction_list_msg(instr, e, "train", world.max_steps, run_id=RUN))
    return out


def _observations(world, episodes, step=0):
    out = []
    for i, e in enumerate(episodes):
        instr = world.instruction_list(i)
        digest = P.instructions_digest("train", [x.kind for x in instr], [x.obj for x in instr],
                                       [x.text for x in instr], world.max_steps)
        info = P.ObservationInfo(e, step, int(world.map_size[i]), int(world.agent[i, 0]), int(world.agent[i, 1]),
                                 0.0, 0.0, False, False, 0, len(instr), 0, instr[0].text, RUN, digest)
        out.append(C.observation_msg(world.obs[i], info))
    return out


def _obs_batch(observations):
    return OBSERVATION_BATCH.pack(M.ObservationBatch(), observations, run_id=RUN, world="original",
                                  channels=18, height=10, width=10)


def _keys(layout, msg, done=None):
    return [(e.episode, e.step) + (() if done is None else (e.done,)) for e in layout.split(msg)]


def test_subtask_controller_answers_a_batch_and_counts_its_bad_elements(ros_context, make_node, harness):  # noqa: F811
    from hcrl_ros.ros.subtask_controller_node import SubtaskControllerNode

    node = SubtaskControllerNode(context=ros_context, namespace=NS, parameter_overrides=_overrides(status_period=0.0))
    h = harness(node)
    env, meta = h.add(make_node("fake_env", namespace=NS)), h.add(make_node("fake_meta", namespace=NS))
    terms, actions = [], []
    obs_pub = env.create_publisher(M.ObservationBatch, OBSERVATION_BATCH_TOPIC, ROUND_QOS)
    env.create_subscription(M.ActionBatch, ACTION_BATCH_TOPIC, actions.append, ROUND_QOS)
    meta.create_subscription(M.TerminationBatch, TERMINATION_BATCH_TOPIC, terms.append, ROUND_QOS)
    sub_pub = meta.create_publisher(M.SubtaskArgumentsBatch, SUBTASK_BATCH_TOPIC, ROUND_QOS)
    assert wait_until(lambda: obs_pub.get_subscription_count() and sub_pub.get_subscription_count()
                      and node.action_batch_pub.get_subscription_count()
                      and node.termination_batch_pub.get_subscription_count(), 10)
    world = _batch_world()
    elements = _observations(world, [0, 1, 2])
    elements[1].agent_row = (elements[1].agent_row + 1) % 10  # disagrees with its grid
    malformed = _obs_batch(elements)
    malformed.step = malformed.step[:2]  # arrays of different lengths: the whole message is refused
    obs_pub.publish(malformed)
    assert h.spin_until(lambda: node.reject.counts.get("observation_batch.invalid") == 1)
    obs_pub.publish(_obs_batch(elements))
    assert h.spin_until(lambda: len(terms) == 1)
    assert [(t.episode, t.step, t.in_force) for t in TERMINATION_BATCH.split(terms[0])] == [(0, 0, False),
                                                                                           (2, 0, False)]
    assert node.reject.counts == {"observation_batch.invalid": 2}
    bad = C.subtask_msg(2, 0, P.SubtaskDecision(0, 0))
    bad.verb = 7
    sub_pub.publish(SUBTASK_BATCH.pack(M.SubtaskArgumentsBatch(), [C.subtask_msg(0, 0, P.SubtaskDecision(0, 1)), bad]))
    assert h.spin_until(lambda: len(actions) == 1)
    expected = int(subtask_expert(world.obs[:1], np.array([0]), np.array([1]))[0][0])
    assert [(a.episode, a.step, a.action) for a in ACTION_BATCH.split(actions[0])] == [(0, 0, expected)]
    assert h.spin_until(lambda: node.reject.counts.get("subtask_batch.invalid") == 1)


def test_meta_controller_answers_a_batch_and_counts_its_bad_elements(ros_context, make_node, harness):  # noqa: F811
    from hcrl_ros.ros.meta_controller_node import MetaControllerNode

    # decide_early off: the scripted policy would answer at the observations, before the terminations tested here
    node = MetaControllerNode(context=ros_context, namespace=NS,
                              parameter_overrides=_overrides(status_period=0.0, max_batch=3, decide_early=False))
    h = harness(node)
    env, sc = h.add(make_node("fake_env", namespace=NS)), h.add(make_node("fake_sc", namespace=NS))
    subtasks = []
    obs_pub = env.create_publisher(M.ObservationBatch, OBSERVATION_BATCH_TOPIC, ROUND_QOS)
    list_pub = env.create_publisher(M.InstructionList, INSTRUCTIONS_TOPIC, LATCHED_QOS)
    term_pub = sc.create_publisher(M.TerminationBatch, TERMINATION_BATCH_TOPIC, ROUND_QOS)
    sc.create_subscription(M.SubtaskArgumentsBatch, SUBTASK_BATCH_TOPIC, subtasks.append, ROUND_QOS)
    assert wait_until(lambda: obs_pub.get_subscription_count() and term_pub.get_subscription_count()
                      and list_pub.get_subscription_count() and node.subtask_batch_pub.get_subscription_count(), 10)
    world = _batch_world()
    for lst in _lists(world, [0, 1, 2]):
        list_pub.publish(lst)
    assert h.spin_until(lambda: len(node.core.candidates) == 3)
    obs_pub.publish(_obs_batch(_observations(world, [0, 1, 2])))
    assert h.spin_until(lambda: len(node.core.followed) == 3)
    bad = C.termination_msg(1, 0, None, None, 0.0, False)
    bad.verb = 2  # no subtask in force, yet a verb
    term_pub.publish(TERMINATION_BATCH.pack(M.TerminationBatch(), [
        C.termination_msg(0, 0, None, None, 0.0, False), bad, C.termination_msg(2, 0, None, None, 0.0, False)]))
    assert h.spin_until(lambda: len(subtasks) == 1)
    got = SUBTASK_BATCH.split(subtasks[0])
    assert sorted((s.episode, s.step) for s in got) == [(0, 0), (2, 0)]
    for s in got:  # the current instruction's subtask (or an interrupt for an enemy)
        assert s.instruction_text == world.instruction_list(s.episode)[0].text
    assert node.reject.counts == {"termination_batch.invalid": 1}


def _fake_controllers(h, make_node):
    """Two nodes with the controllers' batch endpoints: (subtask controller, meta controller, the observation
    batches received, the action batch publisher)."""
    sc, meta = h.add(make_node("fake_sc", namespace=NS)), h.add(make_node("fake_meta", namespace=NS))
    got = []
    sc.create_subscription(M.ObservationBatch, OBSERVATION_BATCH_TOPIC, got.append, ROUND_QOS)
    meta.create_subscription(M.ObservationBatch, OBSERVATION_BATCH_TOPIC, lambda m: None, ROUND_QOS)
    act_pub = sc.create_publisher(M.ActionBatch, ACTION_BATCH_TOPIC, ROUND_QOS)
    sc.create_subscription(M.SubtaskArgumentsBatch, SUBTASK_BATCH_TOPIC, lambda m: None, ROUND_QOS)
    sc.create_publisher(M.TerminationBatch, TERMINATION_BATCH_TOPIC, ROUND_QOS)
    meta.create_subscription(M.TerminationBatch, TERMINATION_BATCH_TOPIC, lambda m: None, ROUND_QOS)
    meta.create_publisher(M.SubtaskArgumentsBatch, SUBTASK_BATCH_TOPIC, ROUND_QOS)
    return sc, meta, got, act_pub


def test_env_node_steps_its_batch_and_aborts_only_the_unanswered_row(ros_context, make_node, harness):  # noqa: F811
    from hcrl_ros.ros.env_node import EnvNode

    env = EnvNode(context=ros_context, namespace=NS, parameter_overrides=_overrides(
        batch=3, seed=2, action_timeout=1.0, resend_period=0.0, status_period=0.0, image_rate=0.0))
    h = harness(env)
    sc, meta, got, act_pub = _fake_controllers(h, make_node)
    lists, summaries = [], []
    meta.create_subscription(M.InstructionList, INSTRUCTIONS_TOPIC, lists.append, LATCHED_READER_QOS)
    meta.create_subscription(M.EpisodeSummary, EPISODE_SUMMARY_TOPIC, summaries.append, SUMMARY_QOS)
    assert h.spin_until(lambda: len(got) == 1 and len(lists) == 3, 20), "the env never started its batch"
    assert _keys(OBSERVATION_BATCH, got[0], done=True) == [(0, 0, False), (1, 0, False), (2, 0, False)]
    assert [lst.episode for lst in lists] == [0, 1, 2]
    # a bad action for episode 1 and a good one for episode 0: nothing steps yet (episode 2 and 1 wait)
    bad = C.action_msg(1, 0, 0)
    bad.action = 99
    act_pub.publish(ACTION_BATCH.pack(M.ActionBatch(), [C.action_msg(0, 0, 0), bad]))
    assert h.spin_until(lambda: env.reject.counts.get("action.invalid") == 1)
    malformed = ACTION_BATCH.pack(M.ActionBatch(), [C.action_msg(2, 0, 0)])
    malformed.probabilities = [0.5, 0.5]  # 2 entries for 1 element: refused whole
    act_pub.publish(malformed)
    assert h.spin_until(lambda: env.reject.counts.get("action.invalid") == 2)
    act_pub.publish(ACTION_BATCH.pack(M.ActionBatch(), [C.action_msg(2, 0, 0), C.action_msg(0, 0, 0)]))  # 0: duplicate
    assert h.spin_until(lambda: env.reject.counts.get("action.duplicate") == 1)
    assert len(got) == 1
    # episode 1 never gets its action: aborted alone after action_timeout, episodes 0 and 2 stepped
    assert h.spin_until(lambda: len(got) == 2 and len(summaries) == 1 and len(lists) == 4, 5)
    assert [(s.episode, s.aborted) for s in summaries] == [(1, True)] and "action_timeout" in summaries[0].abort_reason
    assert _keys(OBSERVATION_BATCH, got[1]) == [(0, 1), (3, 0), (2, 1)]
    assert [lst.episode for lst in lists] == [0, 1, 2, 3]
    act_pub.publish(ACTION_BATCH.pack(M.ActionBatch(), [C.action_msg(e, s, 0) for e, s in ((3, 0), (0, 1), (2, 1))]))
    assert h.spin_until(lambda: len(got) == 3)
    assert _keys(OBSERVATION_BATCH, got[2]) == [(0, 2), (3, 1), (2, 2)]
    assert env.stats()["steps"] == 2 + 3


def test_cost_to_go_cache_gives_cost_to_go_row_by_row():
    """The subtask expert's batched plans (policies.ExpertSubtask.act_batch) come from a cache keyed by row:
    the same maps as cost_to_go at any batch size, a row planned in a batch found again alone and back."""
    from hcrl_ros.world.experts import CostToGoCache, cost_to_go

    world = _batch_world(8, seed=5)
    cache, rng = CostToGoCache(), np.random.default_rng(0)
    for _ in range(30):
        block, water = world.obs[:, 1].astype(bool), world.obs[:, 2].astype(bool)
        goal = world.obs[:, 3 + rng.integers(0, 15, 8)].astype(bool)[np.arange(8), np.arange(8)]
        for rows in (np.arange(8), np.arange(3), np.array([5])):
            assert np.array_equal(cache(block[rows], water[rows], goal[rows]),
                                  cost_to_go(block[rows], water[rows], goal[rows]))
        world.step(rng.integers(0, 13, 8))
    assert cache.hits > cache.misses > 0 and len(cache.maps) <= cache.size == 64


def test_env_node_waits_for_its_summary_subscribers(ros_context, make_node, harness):  # noqa: F811
    """`summary_subscribers` (hcrl run: its monitor, and the recorder): no episode starts before episode_summary
    has them, so a late-matched monitor misses no summary (at B = 64 over 100 summaries come in a second,
    more than the topic's history holds: `hcrl run --batch 64 --episodes 2000` reported 1,761)."""
    from hcrl_ros.ros.env_node import EnvNode

    env = EnvNode(context=ros_context, namespace=NS, parameter_overrides=_overrides(
        batch=2, seed=2, summary_subscribers=1, resend_period=0.0, status_period=0.0, image_rate=0.0))
    h = harness(env)
    sc, meta, got, _ = _fake_controllers(h, make_node)
    assert h.spin_until(lambda: env._peers_in_graph() and env.obs_pub.get_subscription_count() >= 2, 20)
    assert not h.spin_until(lambda: got, 1.5), "the env started without its summary subscriber"
    assert env.phase == "waiting_peers"
    meta.create_subscription(M.EpisodeSummary, EPISODE_SUMMARY_TOPIC, lambda m: None, SUMMARY_QOS)
    assert h.spin_until(lambda: got, 20), "the env never started once its summary subscriber came"


def test_the_in_process_batched_baseline_plays_the_experts_episodes():
    """`hcrl bench nodes --batch-sizes`' compute floor calls the batch policies as the nodes do: the experts
    complete their lists in it (a row's next episode starting with no subtask in force)."""
    from hcrl_ros.ros.bench_nodes import in_process_batch_rate

    result = in_process_batch_rate(4, 150, seed=2)
    assert result["episodes"] >= 10 and result["successes"] >= 0.9 * result["episodes"], result
    assert result["steps_per_s"] > 0 and set(result["compute_us"]) == {"world_step", "decide", "termination", "action"}
