"""Simulation without ROS: one plant or a batch, and a result written as a bag."""
