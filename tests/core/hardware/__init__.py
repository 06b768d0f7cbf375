"""Tests of arc_servo.hardware."""
