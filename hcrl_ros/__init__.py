"""hcrl_ros: communicating hierarchical neural controllers for zero-shot task generalization, on ROS 2."""
