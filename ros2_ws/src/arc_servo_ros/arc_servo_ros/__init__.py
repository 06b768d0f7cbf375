"""ROS 2 node wrappers around the arc_servo library."""
