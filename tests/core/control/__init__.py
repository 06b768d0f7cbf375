"""Tests of arc_servo.control."""
