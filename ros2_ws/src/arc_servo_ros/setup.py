"""Python package of the ROS 2 nodes (built by colcon; the library itself is src/arc_servo)."""

from glob import glob

from setuptools import find_packages, setup

package_name = "arc_servo_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml") + glob("config/*.xml") + glob("config/*.json")),
        # The scenario files live with the library (one copy); installed here too, so
        # `ros2 pkg prefix`-style users find them under share/.
        ("share/" + package_name + "/scenarios", glob("../../../src/arc_servo/scenarios/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="arc-servo maintainers",
    maintainer_email="arc-servo@example.invalid",
    description="ROS 2 nodes for the arc-servo servo-loop emulation",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "plant_sim = arc_servo_ros.plant_sim:main",
            "arc_controller = arc_servo_ros.arc_controller:main",
            "trajectory = arc_servo_ros.trajectory:main",
            "recorder = arc_servo_ros.recorder:main",
            "bag_player = arc_servo_ros.bag_player:main",
            "servo_driver = arc_servo_ros.servo_driver:main",
            "ros2_control_bridge = arc_servo_ros.ros2_control_bridge:main",
            "graph = arc_servo_ros.compose:main",
            "live = arc_servo_ros.live:main",
        ],
    },
)
