"""Tests of arc_servo.sim."""
