"""Tests that need rclpy and the colcon overlay (arc_servo_ros); conftest.py decides whether they run."""
