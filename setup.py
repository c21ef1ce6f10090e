from glob import glob

from setuptools import find_packages, setup

package_name = "hcrl_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", sorted(glob("config/*.yaml"))),
    ],
    install_requires=["setuptools"],
    # `hcrl reproduce --workers N / --ray-address ADDR` (docs/design.md §7); not in requirements.lock
    # bench: Minigrid, which `hcrl bench world` times beside our Gymnasium env when it is installed
    extras_require={"ray": ["ray==2.60.0"], "bench": ["minigrid==3.2.0"]},
    zip_safe=True,
    maintainer="hcrl_ros maintainers",
    maintainer_email="maintainers@hcrl-ros.dev",
    description="Communicating hierarchical neural controllers for zero-shot task generalization on ROS 2",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "hcrl = hcrl_ros.cli:main",
            "env_node = hcrl_ros.ros.env_node:main",
            "meta_controller_node = hcrl_ros.ros.meta_controller_node:main",
            "subtask_controller_node = hcrl_ros.ros.subtask_controller_node:main",
            "recorder_node = hcrl_ros.ros.recorder_node:main",
        ],
    },
)
