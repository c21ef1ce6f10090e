"""The 3D block world through the ROS nodes (docs/design.md §8), fast: the env, meta controller and subtask
controller nodes in one process over real DDS play the batched world's own episode with the experts, the
first-person image on camera/image_raw beside every observation; bad input (an unknown colour or verb, a 3D
split that does not exist, a pose outside the map, an image of the wrong size, ids out of the 3D range) is a
clear error or a counted rejection. The whole system (`hcrl run --world 3d --bag`, the bag in every reader)
is test_foxglove.py's slow test."""
from __future__ import annotations

import time
import uuid

import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from rclpy.serialization import deserialize_message, serialize_message

import hcrl_msgs.msg as M
from hcrl_ros import protocol as P
from hcrl_ros.ros import convert as C
from hcrl_ros.ros.qos import CAMERA_IMAGE_TOPIC, EPISODE_SUMMARY_TOPIC, OBSERVATION_TOPIC, ROUND_QOS, SUMMARY_QOS
from hcrl_ros.world3d.experts import Expert3D
from hcrl_ros.world3d.world import BatchedWorld3D, World3DConfig


def _overrides(**values):
    return [Parameter(k, value=v) for k, v in values.items()]


def _expert_episode(split: str, seed: int) -> list[int]:
    """The actions of the batched Near-Optimal expert in the first episode of BatchedWorld3D(1, split, seed)."""
    world = BatchedWorld3D(1, World3DConfig(split=split), seed)
    world.reset()
    expert, actions = Expert3D(world, near_optimal=True), []
    while True:
        action = expert.act()
        actions.append(int(action[0]))
        if world.step(action)[2][0]:
            return actions


def test_3d_nodes_play_the_batched_worlds_episode_with_the_camera_beside(ros_context, make_node):
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    from hcrl_ros.ros.env_node import EnvNode
    from hcrl_ros.ros.meta_controller_node import MetaControllerNode
    from hcrl_ros.ros.subtask_controller_node import SubtaskControllerNode

    ns, seed = f"/r3d_{uuid.uuid4().hex[:6]}", 4
    quiet = dict(status_period=0.0, observers=1)
    nodes = [EnvNode(context=ros_context, namespace=ns, parameter_overrides=_overrides(
                 world="3d", split="train", seed=seed, episodes=1, trajectory_log="", image_rate=0.0, **quiet)),
             MetaControllerNode(context=ros_context, namespace=ns, parameter_overrides=_overrides(**quiet)),
             SubtaskControllerNode(context=ros_context, namespace=ns, parameter_overrides=_overrides(**quiet))]
    env = nodes[0]
    watcher = make_node("watcher", namespace=ns)  # the observer: every round topic's passive subscriber
    observations, images, summaries, actions = [], [], [], []
    watcher.create_subscription(M.Observation, OBSERVATION_TOPIC, observations.append, ROUND_QOS)
    watcher.create_subscription(M.Action, "action", lambda m: actions.append(m), ROUND_QOS)
    watcher.create_subscription(M.Termination, "termination", lambda m: None, ROUND_QOS)
    watcher.create_subscription(M.SubtaskArguments, "subtask", lambda m: None, ROUND_QOS)
    watcher.create_subscription(M.EpisodeSummary, EPISODE_SUMMARY_TOPIC, summaries.append, SUMMARY_QOS)
    # best effort, as `ros2 topic hz` subscribes: the env's reliable camera publisher matches it
    watcher.create_subscription(Image, CAMERA_IMAGE_TOPIC, images.append, qos_profile_sensor_data)
    executor = SingleThreadedExecutor(context=ros_context)
    for node in [*nodes, watcher]:
        executor.add_node(node)
    try:
        deadline = time.monotonic() + 90
        while not summaries and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
            for node in nodes:
                node.tick()
        end = time.monotonic() + 1.0  # the last images and actions on their way
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)
        assert summaries, f"no episode summary; env {env.status_line()}"
        summary = summaries[0]
        assert summary.success and not summary.aborted
        assert [m.action for m in actions] == _expert_episode("train", seed)
        assert all(m.action_name and len(m.action_name) for m in actions)
        assert [n.reject.total() for n in nodes] == [0, 0, 0], [dict(n.reject.counts) for n in nodes]
        first = observations[0]
        assert (first.world, first.channels, first.height, first.width, first.map_size) == ("3d", 9, 12, 12, 12)
        assert observations[-1].done and len(observations) == summary.steps + 1
        # every observation's image on camera/image_raw too (best effort on one machine: none lost here)
        assert len(images) == len(observations)
        for obs, image in zip(observations, images):
            assert (image.height, image.width, image.encoding, image.header.frame_id) == (64, 64, "rgb8", "hcrl_camera")
            assert image.header.stamp == obs.header.stamp and bytes(image.data) == bytes(obs.camera.data)
    finally:
        executor.shutdown()
        for node in nodes:
            node.destroy_node()


def _world_observation(seed: int = 1):
    from hcrl_ros.ros.worlds import BlockWorld

    adapter = BlockWorld()
    world = adapter.new_world(World3DConfig(split="train"), seed)
    world.reset()
    info = P.ObservationInfo(0, 0, 12, int(world.agent[0, 0]), int(world.agent[0, 1]), 0.0, 0.0, False, False, 0,
                             int(world.num_instructions[0]), 0, "Visit red", "0123456789abcdef",
                             "0123456789abcdef")
    return world, adapter.observation_msg(adapter.state(world), info, None, None)


def test_3d_observation_round_trip_over_cdr():
    world, msg = _world_observation()
    msg = deserialize_message(serialize_message(msg), M.Observation)
    obs = C.observation_from_msg(msg)
    assert isinstance(obs, C.Observation3D)
    assert np.array_equal(obs.cells, world.cells[0]) and np.array_equal(obs.agent, world.agent[0])
    assert (obs.yaw, obs.pitch) == (int(world.yaw[0]), 0) and np.array_equal(obs.camera, world.obs[0])
    assert C.world_spec(msg.world) is C.SPEC_3D


@pytest.mark.parametrize("change, reason", [
    (lambda m: setattr(m.camera, "width", 32), "camera image 64x32 'rgb8'"),
    (lambda m: setattr(m.camera, "data", bytes(100)), "camera image has 100 bytes, expected 12288"),
    (lambda m: setattr(m.camera, "encoding", "bgr8"), "expected 64x64 'rgb8'"),
    (lambda m: setattr(m, "agent_yaw", 5), "yaw 5 outside 0..3"),
    (lambda m: setattr(m, "agent_pitch", 2), "pitch 2 outside -1..1"),
    (lambda m: setattr(m, "world", "4d"), "observation world '4d' unknown (known: original, forgiving, 3d)"),
    (lambda m: setattr(m, "map_size", 10), "3D observation map_size 10, expected 12"),
    (lambda m: setattr(m, "channels", 18), "3D observation shape 18x12x12, expected 9x12x12"),
])
def test_a_bad_3d_observation_is_rejected_with_its_reason(change, reason):
    _, msg = _world_observation()
    change(msg)
    with pytest.raises(C.Rejected, match=reason.replace("(", r"\(").replace(")", r"\)")):
        C.observation_from_msg(msg)


def test_a_3d_pose_outside_the_map_or_on_a_block_is_rejected():
    world, msg = _world_observation()
    grid = np.frombuffer(msg.grid, dtype=np.uint8).reshape(9, 12, 12).copy()
    grid[8] = 0
    grid[8, 0, 0] = 1  # the agent on the outer ring, among the walls
    msg.grid, msg.agent_row, msg.agent_col = grid.tobytes(), 0, 0
    with pytest.raises(C.Rejected, match=r"agent at \(0, 0\) is outside the map's inside 1..10"):
        C.observation_from_msg(msg)
    r, c = np.argwhere(world.cells[0, 1:-1, 1:-1] != 0)[0] + 1  # a wall or block inside the ring
    grid[8] = 0
    grid[8, r, c] = 1
    msg.grid, msg.agent_row, msg.agent_col = grid.tobytes(), r, c
    with pytest.raises(C.Rejected, match=rf"agent at \({r}, {c}\) stands on a non-empty cell"):
        C.observation_from_msg(msg)


def test_3d_answers_name_colours_and_3d_actions_and_refuse_2d_ids():
    sub = C.subtask_msg(0, 3, P.SubtaskDecision(1, 0, pointer=0, instruction_text="Pick up red"), spec=C.SPEC_3D)
    assert (sub.verb_name, sub.target_name) == ("pick_up", "red") and C.subtask_from_msg(sub, C.SPEC_3D) == (1, 0)
    act = C.action_msg(0, 3, 8, spec=C.SPEC_3D)
    assert act.action_name == "transform" and C.action_from_msg(act, C.SPEC_3D) == 8
    with pytest.raises(C.Rejected, match="action 9 out of range 0..8"):
        C.action_from_msg(M.Action(action=9), C.SPEC_3D)
    with pytest.raises(C.Rejected, match="subtask target colour 7 out of range 0..6"):
        C.subtask_from_msg(M.SubtaskArguments(verb=0, target=7), C.SPEC_3D)
    with pytest.raises(C.Rejected, match="does not match its id"):
        C.action_from_msg(M.Action(action=8, action_name="transform_west"), C.SPEC_3D)
    # an instruction list's texts say its world: 3D words are checked as 3D, others as 2D
    lst = C.instruction_list_msg([type("I", (), {"kind": 1, "obj": 3, "text": "Pick up yellow"})()], 0, "train", 60,
                                 run_id="0123456789abcdef")
    assert C.instruction_list_from_msg(lst).texts == ("Pick up yellow",)
    lst.texts = ["Pick up blue"]
    with pytest.raises(C.Rejected, match="does not match kind 1, object 3"):
        C.instruction_list_from_msg(lst)


@pytest.mark.parametrize("overrides, reason", [
    ({"instructions": "Visit cyan"}, "unknown colour 'cyan' (known: red, blue, yellow, brown, purple, black)"),
    ({"instructions": "Paint red"}, "unknown verb 'paint'"),
    ({"instructions": "Visit cow"}, "unknown colour 'cow'"),
    ({"split": "validation"}, "unknown 3D split 'validation' (known: train, test1, test2)"),
])
def test_the_3d_env_refuses_bad_parameters_with_the_reason(ros_context, overrides, reason):
    from hcrl_ros.ros.env_node import EnvNode

    with pytest.raises(ValueError, match=reason.replace("(", r"\(").replace(")", r"\)")):
        EnvNode(context=ros_context, namespace="/r3d_bad", parameter_overrides=_overrides(world="3d", **overrides))


def test_learned_policies_refuse_the_3d_world(tmp_path):
    from hcrl_ros.cli import main
    from hcrl_ros.rounds.policies import WorldPolicies, make_subtask_policy

    checkpoint = {"checkpoint": "models/subtask_controller.pt"}
    policies = WorldPolicies(lambda world: make_subtask_policy("learned", checkpoint, world))
    with pytest.raises(C.Rejected, match="no learned controller of the 3D world exists yet"):
        policies.get("3d")
    assert policies.get("forgiving") is policies.get("original")
    assert main(["run", "--world", "3d", "--learned", "--log-dir", str(tmp_path)]) == 2
