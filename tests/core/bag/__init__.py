"""Tests of arc_servo.bag."""
