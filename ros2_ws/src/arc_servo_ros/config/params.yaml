# ROS 2 parameters for the arc_servo_ros nodes (filled in later).
