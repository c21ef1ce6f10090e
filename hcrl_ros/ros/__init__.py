"""The ROS 2 layer of hcrl_ros: rclpy nodes, message conversion, QoS, recorder and replay.

This is the only package that imports rclpy and hcrl_msgs; the world, agents and training code below it
import and test without ROS. Shared QoS profiles, topic names and discovery helpers live in `.qos`:

    from hcrl_ros.ros.qos import ROUND_QOS, LATCHED_QOS, SUMMARY_QOS, TOPICS, wait_for_subscribers
"""
