"""Rosbag2 (MCAP) writing, reading and repair of servo-loop data, without rclpy.

Bags are rosbag2 version 9 directories with one MCAP file, written with
:mod:`rosbags`. They can be played with ``ros2 bag play`` and read with the
``mcap`` library. Servo topics follow :mod:`arc_servo.contract`.

Every chunk carries its CRC, and a closed file its data-section and summary CRCs
(:class:`CrcMcapWriter`); :func:`read_bag` checks them and the Statistics record
(:mod:`.integrity`) and refuses a damaged bag (:class:`~arc_servo.errors.BagDamagedError`).

The run configuration is stored in the bag's ``custom_data`` (see
:func:`make_custom_data`) under :data:`CONFIG_KEY` as a JSON string, next to
:data:`VERSION_KEY` and :data:`SOURCE_KEY`.

CDR encoding of ``Float64MultiArray`` is done here with :mod:`struct`: the
bytes before ``data`` only depend on the field labels, so they are built once
per label list. The result is byte-identical to the rosbags typestore
serializer, and to rclpy's ``serialize_message`` except for alignment padding
bytes, which rclpy (Fast CDR) leaves uninitialized while we write zeros.

"""

# each module names its public API in its __all__; the package re-exports them (PEP 8's use of import *)
from . import codec, integrity, metadata, reader, writer
from .codec import *  # noqa: F403
from .integrity import *  # noqa: F403
from .metadata import *  # noqa: F403
from .reader import *  # noqa: F403
from .writer import *  # noqa: F403

__all__ = [*codec.__all__, *integrity.__all__, *metadata.__all__, *reader.__all__, *writer.__all__]
