"""Tests of arc_servo.model."""
