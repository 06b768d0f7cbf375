"""The test suite: tests/core needs no ROS, tests/ros needs rclpy and the colcon overlay."""
