"""The env node's camera-like view (`view/image`) and drawings of recorded episodes (`hcrl render --bag`).

One `hcrl run --bag --image-rate` per module (the system's real nodes over DDS): its recorded pictures must be
the renderer's drawing of the recorded observation with the same stamp, while the protocol's rounds stay whole
(every episode complete, for the offline reader too); `hcrl render --bag` draws a recorded episode, one frame
per observation, and refuses what it cannot draw with the reason.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from PIL import Image as PILImage

from hcrl_ros import bags as B
from hcrl_ros.commands.render_commands import bag_episode
from hcrl_ros.world import render
from hcrl_ros.world.tasks import Instruction

from test_bag import synthetic_episodes, write_bag

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def _hcrl(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "hcrl_ros.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, env=ENV, timeout=timeout)


@pytest.fixture(scope="module")
def view_bag(tmp_path_factory):
    """(bag, namespace, hcrl run's JSON) of 2 train episodes with a picture of every observation asked for (an
    image rate above the round rate), recorded."""
    root = tmp_path_factory.mktemp("view")
    ns = f"/view_{uuid.uuid4().hex[:6]}"
    run = _hcrl("run", "--episodes", 2, "--split", "train", "--image-rate", 1000, "--namespace", ns,
                "--bag", root / "bag", "--log-dir", root / "logs", "--json", timeout=240)
    assert run.returncode == 0, run.stderr[-3000:]
    return root / "bag", ns, json.loads(run.stdout.strip().splitlines()[-1])


def _expected_picture(obs, listing) -> np.ndarray:
    """The renderer's drawing of a recorded Observation (decoded by rosbags or mcap_ros2), built field by field."""
    return render.render_frame(render.Frame(
        obs=np.frombuffer(bytes(obs.grid), np.uint8).reshape(obs.channels, obs.height, obs.width),
        instructions=[Instruction(int(k), int(o)) for k, o in zip(listing.kinds, listing.objects)],
        current_instruction=int(obs.current_instruction), step=int(obs.step), max_steps=int(listing.max_steps),
        episode_return=float(obs.episode_return), last_reward=None if obs.step == 0 else float(obs.reward),
        outcome=("success" if obs.success else "timeout") if obs.done else None, map_size=int(obs.map_size)))


def test_recorded_pictures_are_the_drawing_of_their_observations(view_bag):
    from rosbags.highlevel import AnyReader

    bag, ns, result = view_bag
    with AnyReader([bag]) as reader:
        messages = [(c.topic, reader.deserialize(raw, c.msgtype)) for c, _, raw in reader.messages()]
    lists = {m.episode: m for topic, m in messages if topic == f"{ns}/instructions"}
    observations = {(m.header.stamp.sec, m.header.stamp.nanosec): m for topic, m in messages
                    if topic == f"{ns}/observation"}
    pictures = [m for topic, m in messages if topic == f"{ns}/view/image"]
    # Drawn at every observation (15-25 ms each); the recorder, behind on 1.4 MB frames, may lose some
    # (VIEW_QOS keeps 5), never all.
    assert len(pictures) >= 3, len(pictures)
    for picture in pictures:
        assert (picture.encoding, picture.header.frame_id, picture.is_bigendian) == ("rgb8", "hcrl_grid", 0)
        assert (picture.height, picture.width) == render.frame_size() and picture.step == 3 * picture.width
        obs = observations[(picture.header.stamp.sec, picture.header.stamp.nanosec)]  # stamp = the observation's
        pixels = np.asarray(picture.data, np.uint8).reshape(picture.height, picture.width, 3)
        np.testing.assert_array_equal(pixels, _expected_picture(obs, lists[obs.episode]),
                                      err_msg=f"episode {obs.episode} step {obs.step}")

    # The pictures go out from a participant of their own: the rounds are whole, and the offline reader and
    # `hcrl bag info` read the bag as before, the pictures left out or counted.
    episodes, report = B.read_episodes(bag)
    assert report.episodes == 2 and not report.skipped and result["completed_episodes"] == 2, report.as_dict()
    info = json.loads(_hcrl("bag", "info", bag, "--json").stdout)
    counts = {t["name"]: t["message_count"] for t in info["topics"]}
    assert info["episodes"] == 2 and counts[f"{ns}/view/image"] == len(pictures)
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in B.read_metadata(bag)["topics_with_message_count"]}
    (offered,) = topics[f"{ns}/view/image"]["offered_qos_profiles"]
    assert (offered["reliability"], offered["durability"]) == ("reliable", "volatile")


def test_hcrl_render_bag_draws_the_recorded_episode(view_bag, tmp_path):
    bag, ns, result = view_bag
    episode = result["episodes"][1]
    out = tmp_path / "episode1.gif"
    p = _hcrl("render", "--bag", bag, "--episode", 1, "--out", out, "--png", tmp_path / "last.png")
    assert p.returncode == 0, p.stderr
    assert f"{episode['steps'] + 1} frames" in p.stdout and f"steps {episode['steps']}" in p.stdout
    with PILImage.open(out) as gif:
        assert gif.n_frames == episode["steps"] + 1 and gif.size == (render.WIDTH, render.HEIGHT)
    # the last frame is the drawing of the recorded terminal observation (nothing answered it: no extra text)
    frames, summary = bag_episode(str(bag), 1)
    assert summary["finished"] and summary["success"] == episode["success"] and summary["steps"] == episode["steps"]
    recorded = next(g for g in B.iter_episodes(bag) if g.episode == 1 and g.observations)
    with PILImage.open(tmp_path / "last.png") as png:
        np.testing.assert_array_equal(np.asarray(png.convert("RGB")), frames[-1])
    np.testing.assert_array_equal(frames[-1], _expected_picture(recorded.observations[episode["steps"]],
                                                                recorded.bound_instructions()[0]))


def test_hcrl_render_bag_refuses_what_it_cannot_draw(view_bag, tmp_path):
    bag, ns, result = view_bag
    p = _hcrl("render", "--bag", bag, "--episode", 9, "--out", tmp_path / "x.gif")
    assert p.returncode == 2 and f"{bag}: no episode 9 in the bag (recorded: episodes 0, 1)" in p.stderr, p.stderr
    assert not (tmp_path / "x.gif").exists()
    p = _hcrl("render", "--episode", 1, "--out", tmp_path / "x.gif")
    assert p.returncode == 2 and "--episode needs --bag" in p.stderr

    with pytest.raises(FileNotFoundError, match="no bag at"):
        bag_episode(str(tmp_path / "missing"), 0)
    messages = synthetic_episodes(episodes=2, steps=4)
    only_actions = write_bag(tmp_path / "actions", [m for m in messages if m.topic.endswith("/action")])
    with pytest.raises(ValueError, match="no hcrl_msgs/msg/Observation topic to draw from"):
        bag_episode(str(only_actions), 0)
    gap = write_bag(tmp_path / "gap", [m for m in messages if not (m.topic.endswith("/observation")
                                                                   and m.msg.episode == 0 and m.msg.step == 2)])
    with pytest.raises(ValueError, match="episode 0 has no observation at step.s. 2:"):
        bag_episode(str(gap), 0)
    frames, summary = bag_episode(str(gap), 1)  # the other episode is whole
    assert len(frames) == 5 and summary["finished"]


def test_view_draws_at_most_image_rate_and_only_for_a_subscriber(ros_context, make_node):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image

    from hcrl_ros import protocol as P
    from hcrl_ros.ros import convert as C
    from hcrl_ros.ros.env_node import EnvNode
    from hcrl_ros.ros.qos import VIEW_QOS, spin_until, wait_until

    ns = f"/view_rate_{uuid.uuid4().hex[:6]}"
    env = EnvNode(namespace=ns, context=ros_context, parameter_overrides=[
        Parameter("image_rate", value=4.0), Parameter("status_period", value=0.0)])
    try:
        w = env.world
        instructions = w.instruction_list(0)
        info = P.ObservationInfo(episode=0, step=0, map_size=int(w.map_size[0]), agent_row=int(w.agent[0, 0]),
                                 agent_col=int(w.agent[0, 1]), reward=0.0, episode_return=0.0, done=False,
                                 success=False, instructions_completed=0, num_instructions=len(instructions),
                                 current_instruction=0, current_instruction_text=instructions[0].text)
        msg = C.observation_msg(w.obs[0], info, stamp=env.stamp())
        assert not env.view.offer(msg, instructions, w.max_steps)  # nobody looks: nothing is drawn
        assert env.compute["render"].n == 0

        viewer = make_node("viewer", namespace=ns)
        got = []
        viewer.create_subscription(Image, "view/image", got.append, VIEW_QOS)
        executor = SingleThreadedExecutor(context=ros_context)
        executor.add_node(viewer)
        assert wait_until(lambda: env.view.publisher.get_subscription_count() == 1, 30)
        sent, start = 0, time.monotonic()
        while time.monotonic() - start < 1.5:  # offered every 10 ms for 1.5 s, at most 4 a second
            sent += env.view.offer(msg, instructions, w.max_steps)
            executor.spin_once(timeout_sec=0.01)
        assert 4 <= sent <= 7 and env.compute["render"].n == sent, sent
        assert spin_until(executor, lambda: len(got) == sent, 30), (len(got), sent)
        executor.shutdown()
        assert got[0].header.stamp == msg.header.stamp
        expected = render.render_frame(render.observation_frame(msg, instructions, w.max_steps))
        np.testing.assert_array_equal(np.asarray(got[-1].data, np.uint8).reshape(expected.shape), expected)
    finally:
        env.destroy_node()


def test_bad_image_rate_is_refused_with_one_line(process):
    env = process.python("-m", "hcrl_ros.ros.env_node", "--ros-args", "-r", "__ns:=/view_bad", "-p",
                         "image_rate:=-1.0", name="env_node")
    assert env.wait(30) == 2
    assert env.output() == "error: parameter image_rate: -1.0 is not allowed: must be >= 0\n", env.output()
