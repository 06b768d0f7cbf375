"""Tests of the ROS-free library arc_servo, one folder per subpackage."""
