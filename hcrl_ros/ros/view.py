"""The env node's camera-like view: the observation just published, drawn as `hcrl render` draws it (the
world adapter's `draw`, hcrl_ros/ros/worlds.py: world/render.py in 2D, world3d/picture.py in 3D), on
`view/image` (sensor_msgs/Image, rgb8, frame_id hcrl_grid, the observation's stamp), at most `rate` pictures
per second and only while it has subscribers.

The publisher lives in a DDS participant of its own (a second rclpy Context): 1.4 MB frames sent from the
env's own participant at 20 Hz or more held its observations back (a median 0.3-0.6 s, against 1.4 ms with
the frames sent from another participant, measured here with the recorder subscribed: docs/design.md §6),
and a lock-step round waits for every observation.
"""
from __future__ import annotations

import time

import rclpy
from rclpy.context import Context
from rclpy.node import Node
from sensor_msgs.msg import Image

from hcrl_ros.ros import convert as C
from hcrl_ros.ros.qos import VIEW_IMAGE_TOPIC, VIEW_QOS

MATCH_TIMEOUT = 10.0  # s: the most the env's first episode waits for the view's subscribers


class ViewPublisher:
    """`view/image` of a RoundNode `owner` (the env node): its name with `_view`, its namespace and domain, the
    topic as the owner resolves it (so its remappings apply); publishing through the owner's retries, the
    drawing time in owner.compute['render']; `draw(obs_msg, instructions, max_steps)` gives the picture [H, W, 3].
    Call close() before the owner is destroyed."""

    def __init__(self, owner, rate: float, draw):
        self.owner = owner
        self.draw = draw
        self.period = 1.0 / rate
        self.topic = owner.resolve_topic_name(VIEW_IMAGE_TOPIC)
        self.context = Context()
        rclpy.init(context=self.context, args=[], domain_id=owner.context.get_domain_id())
        self.node = Node(f"{owner.get_name()}_view", namespace=owner.get_namespace(), context=self.context,
                         start_parameter_services=False, enable_rosout=False)
        self.publisher = self.node.create_publisher(Image, self.topic, VIEW_QOS)
        self._next_at = 0.0
        self._match_deadline: float | None = None
        self._gave_up = False

    def matched(self, subscribers: int) -> bool:
        """True once `subscribers` subscriptions have matched, or MATCH_TIMEOUT s after the first call. This
        participant is discovered apart from the env's: the env's first episode waits for it, so that a
        recorder (an observer) has the first picture, but not for ever (an observer may not subscribe)."""
        count = self.publisher.get_subscription_count()
        if count >= subscribers or self._gave_up:
            return True
        now = time.monotonic()
        self._match_deadline = self._match_deadline or now + MATCH_TIMEOUT
        if now < self._match_deadline:
            return False
        self._gave_up = True
        self.owner.get_logger().warning(
            f"{self.topic} has {count}/{subscribers} subscribers after {MATCH_TIMEOUT:g} s; starting without")
        return True

    def offer(self, obs_msg, instructions, max_steps: int) -> bool:
        """Draw and publish the observation just published if a picture is due and someone subscribes."""
        now = time.monotonic()
        if now < self._next_at or self.publisher.get_subscription_count() == 0:
            return False
        self._next_at = now + self.period
        t0 = time.perf_counter()
        pixels = self.draw(obs_msg, instructions, max_steps)
        self.owner.compute["render"].add(time.perf_counter() - t0)
        return self.owner.publish(self.publisher, C.image_msg(pixels, obs_msg.header.stamp))

    def close(self) -> None:
        self.node.destroy_node()
        self.context.try_shutdown()
