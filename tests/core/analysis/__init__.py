"""Tests of arc_servo.analysis."""
