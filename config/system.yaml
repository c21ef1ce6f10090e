# A typical hcrl_ros system in ROS 2 parameters-file form: the four nodes in the namespace /hcrl, each section
# keyed by its node's fully-qualified name (docs/design.md §2). Every node reads only its own section, so the
# same file goes to each of them:
#   scripts/env_node --ros-args --params-file config/system.yaml        (and likewise the other scripts/*_node)
#   ros2 run hcrl_ros env_node --ros-args --params-file $(ros2 pkg prefix --share hcrl_ros)/config/system.yaml
# A -p after the file overrides it (-p episodes:=0 runs for ever). The parameters and their defaults are in each
# node's module docstring (hcrl_ros/ros/*_node.py) and in `ros2 param describe`.
/hcrl/env:
  ros__parameters:
    split: test1              # train, validation, test1 .. test4
    seed: 0
    episodes: 10              # then the env idles until shut down (0: run for ever)
    world: original           # original, forgiving (the 2D grid world) or 3d (the 3D block world, docs/design.md §8)
    action_timeout: 3.0       # seconds without an action before the episode is aborted
    observers: 1              # the recorder: each episode's first round waits until it is subscribed

/hcrl/meta_controller:
  ros__parameters:
    policy: scripted          # the Near-Optimal expert; learned: with checkpoint: models/meta_controller.pt
    enemy_aware: true         # false: the Shortest-Path expert
    observers: 1

/hcrl/subtask_controller:
  ros__parameters:
    policy: expert            # learned: with checkpoint: models/subtask_controller.pt
    observers: 1

/hcrl/recorder:
  ros__parameters:
    compression: zstd         # bag_path: default ./hcrl_bag_<UTC time> (-p bag_path:=out/run1)
    status_period: 5.0
