"""The bag codec (arc_servo.bag) against rclpy's own serialization of Float64MultiArray."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy import serialization
from std_msgs import msg as std_msgs

from arc_servo.bag import decode_multiarray, encode_multiarray, get_codec

from ..core.bag.test_bag import LABEL_CASES


@pytest.mark.ros
def test_encode_matches_rclpy() -> None:
    exact = 0
    for labels in LABEL_CASES:
        if not labels:
            # Fast CDR aligns even an empty float64 sequence (4 trailing bytes,
            # which rosbags' deserializer rejects); the contract never has one.
            continue
        values = [float(i) - 0.5 for i in range(len(labels))]
        msg = std_msgs.Float64MultiArray()
        msg.layout.dim = [
            std_msgs.MultiArrayDimension(
                label=','.join(labels), size=len(labels), stride=len(labels)
            ),
        ]
        msg.layout.data_offset = 0
        msg.data = values
        reference = serialization.serialize_message(msg)
        ours = encode_multiarray(labels, values)
        assert len(ours) == len(reference)
        # rclpy leaves alignment padding uninitialized: compare all other bytes.
        codec = get_codec(labels)
        mask = np.zeros(len(ours), dtype=bool)
        mask[codec.check] = True
        mask[len(codec.prefix) :] = True
        a = np.frombuffer(ours, np.uint8)
        b = np.frombuffer(reference, np.uint8)
        assert (a[mask] == b[mask]).all(), labels
        if mask.all():
            assert ours == reference
            exact += 1
        labels_back, values_back = decode_multiarray(reference)
        assert labels_back == labels
        np.testing.assert_array_equal(values_back, values)
    assert exact >= 1
