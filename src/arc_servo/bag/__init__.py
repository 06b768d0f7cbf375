"""Rosbag2 (MCAP) writing, reading and repair of servo-loop data, without rclpy.

Bags are rosbag2 version 9 directories with one MCAP file, written with
:mod:`rosbags`. They can be played with ``ros2 bag play`` and read with the
``mcap`` library. Servo topics follow :mod:`arc_servo.contract`.

The run configuration is stored in the bag's ``custom_data`` (see
:func:`make_custom_data`) under :data:`CONFIG_KEY` as a JSON string, next to
:data:`VERSION_KEY` and :data:`SOURCE_KEY`.

CDR encoding of ``Float64MultiArray`` is done here with :mod:`struct`: the
bytes before ``data`` only depend on the field labels, so they are built once
per label list. The result is byte-identical to the rosbags typestore
serializer, and to rclpy's ``serialize_message`` except for alignment padding
bytes, which rclpy (Fast CDR) leaves uninitialized while we write zeros.

"""

from .codec import CDR_LE, MultiArrayCodec, decode_multiarray, encode_clock, encode_multiarray, get_codec, get_store
from .metadata import (CONFIG_KEY, SIDECAR_FILE, SOURCE_KEY, STATUS_KEY, VERSION_KEY, make_custom_data,
                       package_version)
from .reader import BagData, TopicSeries, read_bag, read_with_mcap
from .writer import BagWriter

__all__ = [
    'CDR_LE', 'CONFIG_KEY', 'SIDECAR_FILE', 'SOURCE_KEY', 'STATUS_KEY', 'VERSION_KEY', 'BagData', 'BagWriter',
    'MultiArrayCodec', 'TopicSeries', 'decode_multiarray', 'encode_clock', 'encode_multiarray', 'get_codec',
    'get_store', 'make_custom_data', 'package_version', 'read_bag', 'read_with_mcap',
]
