"""Nobody takes over the agent through `instructions` (docs/design.md §2): the env, meta controller and subtask
controller run as processes (scripted policies) while a node of this process publishes latched lists on the
topic, as `ros2 topic pub` would: a future episode's list with the env's run id but other instructions, a list
of another run id, a list whose texts are not its ids', and a list for the episode in progress. The episodes
are those of the same seed without the spoofer (the in-process experts, as test_ros_faithful shows the
nodes reproduce), the meta controller counts every rejection, and a restarted env (a new run id) is followed.
"""
from __future__ import annotations

from functools import partial

import json
import re

import numpy as np
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor

import hcrl_msgs.msg as M
from hcrl_ros.ros import convert as C
from hcrl_ros.ros.bench_nodes import reference_episodes
from hcrl_ros.ros.qos import spin_until as qos_spin_until
from hcrl_ros.ros.qos import (
    ACTION_TOPIC, EPISODE_SUMMARY_TOPIC, INSTRUCTIONS_TOPIC, LATCHED_QOS, OBSERVATION_TOPIC, ROUND_QOS,
    SUBTASK_TOPIC, SUMMARY_QOS, TERMINATION_TOPIC,
)
from hcrl_ros.world.tasks import Instruction

NS = "/hcrl_spoof"
SEED_A, SEED_B = 4, 9


def _node(process, module, **params):
    args = ["--ros-args", "-r", f"__ns:={NS}", "-p", "status_period:=0.0"]
    for k, v in params.items():
        args += ["-p", f"{k}:={v}"]
    return process.python("-m", f"hcrl_ros.ros.{module}", *args, name=module)


def _run_id(env) -> str:
    return env.wait_for_output(r"env ready: .* run_id=([0-9a-f]{16});", 60).group(1)


def _trajectories(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _assert_same_episodes(got: list[dict], expected: list[dict]):
    assert len(got) == len(expected)
    for e, ref in zip(got, expected):
        assert not e["aborted"] and e["actions"] == ref["actions"], f"episode {e['episode']}: actions differ"
        assert np.array_equal(np.float32(e["rewards"]), np.float32(ref["rewards"]))
        assert (e["steps"], e["success"]) == (ref["steps"], ref["success"])


def test_spoofed_instruction_lists_change_no_episode(process, ros_context, make_node, tmp_path):
    # observers=1: the env starts an episode only once the spoofer (a passive subscriber of every round topic)
    # is matched, so its lists are in place before the first episode
    meta = _node(process, "meta_controller_node", observers=1)
    _node(process, "subtask_controller_node", observers=1)
    log_a, log_b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    env_a = _node(process, "env_node", seed=SEED_A, episodes=2, observers=1, trajectory_log=log_a)
    run_a = _run_id(env_a)

    spoofer = make_node("spoofer", namespace=NS)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(spoofer)

    spin_until = partial(qos_spin_until, executor)

    def spoof(instruction, episode, run_id=run_a, text=None):
        msg = C.instruction_list_msg([instruction], episode, "train", 60, run_id=run_id)
        if text is not None:
            msg.texts = [text]
        return msg

    visit_pig, transform_milk = Instruction(0, 2), Instruction(2, 7)
    publishers = []
    for msg in (spoof(visit_pig, 0), spoof(visit_pig, 1), spoof(visit_pig, 1, run_id="0" * 16),
                spoof(visit_pig, 1, text="Pick up all milk")):
        pub = spoofer.create_publisher(M.InstructionList, INSTRUCTIONS_TOPIC, LATCHED_QOS)  # one each, as
        pub.publish(msg)                                                                    # `ros2 topic pub`
        publishers.append(pub)
    current = spoofer.create_publisher(M.InstructionList, INSTRUCTIONS_TOPIC, LATCHED_QOS)
    assert spin_until(lambda: all(p.get_subscription_count() >= 1 for p in publishers + [current]), 60)
    assert all(p.wait_for_all_acked(Duration(seconds=30)) for p in publishers)

    # then the spoofer becomes the observer the nodes wait for; mid-episode 0 it sends a list for episode 0
    def on_observation(msg):
        if (msg.episode, msg.step, msg.run_id) == (0, 1, run_a):
            current.publish(spoof(transform_milk, 0))

    summaries = []
    spoofer.create_subscription(M.Observation, OBSERVATION_TOPIC, on_observation, ROUND_QOS)
    for topic, kind in ((TERMINATION_TOPIC, M.Termination), (SUBTASK_TOPIC, M.SubtaskArguments),
                        (ACTION_TOPIC, M.Action)):
        spoofer.create_subscription(kind, topic, lambda m: None, ROUND_QOS)
    spoofer.create_subscription(M.EpisodeSummary, EPISODE_SUMMARY_TOPIC, summaries.append, SUMMARY_QOS)
    assert spin_until(lambda: len(summaries) >= 2, 120), f"env A ran {len(summaries)} episodes:\n{env_a.output()[-3000:]}"
    env_a.stop()
    _assert_same_episodes(_trajectories(log_a), reference_episodes(2, seed=SEED_A))

    # the env restarted: a new run id, followed by both controllers
    env_b = _node(process, "env_node", seed=SEED_B, episodes=1, observers=1, trajectory_log=log_b)
    assert _run_id(env_b) != run_a
    assert spin_until(lambda: len(summaries) >= 3, 120), f"env B ran no episode:\n{env_b.output()[-3000:]}"
    _assert_same_episodes(_trajectories(log_b), reference_episodes(1, seed=SEED_B))
    executor.shutdown()

    meta.stop()
    stats = json.loads(re.search(r"final stats (\{.*\})", meta.output()).group(1))
    ignored = stats["ignored"]
    assert ignored.get("instructions.invalid") == 1, stats  # the texts that are not their ids'
    # episode 0's and 1's lists with the env's run id and the other run's list: mismatched; the list sent
    # during episode 0 too, or stale if it came after the episode's end
    assert ignored.get("instructions.mismatched", 0) >= 3, stats
    assert ignored.get("instructions.mismatched", 0) + ignored.get("instructions.stale", 0) == 4, stats
    assert stats["run_changes"] == 1 and stats["rounds"] == sum(s.steps for s in summaries)
