"""Tests of arc_servo.cli."""
