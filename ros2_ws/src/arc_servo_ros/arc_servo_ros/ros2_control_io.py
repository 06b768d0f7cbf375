"""The ros2_control side's topics: one joint of ``sensor_msgs/JointState`` in, a command array out.

ros2_control's ``joint_state_broadcaster`` publishes every joint of a robot in one
``JointState`` (names in any order; position, velocity, effort arrays of the same length or
empty), and a ``forward_command_controller`` (``effort_controllers/JointGroupEffortController``
and the like) takes one ``std_msgs/Float64MultiArray`` with one value per joint it commands,
without a layout. This module is what both ends of that interface need:

- :class:`Ros2ControlSetup`: which joint, which topics, which slot of the command (the node
  parameters of :func:`ros2_control_params`, and ``arc-servo run --plant ros2_control``'s options);
- :class:`JointStateReader`: the bridge's input: (t, x1, x2) of the named joint, every defect
  (joint missing, wrong lengths, NaN, a stamp going back or off this machine's clock, no
  velocity) counted and logged at most once a second per kind;
- :class:`JointCommandWriter`: the bridge's output, one preallocated message;
- :class:`JointStateWriter`, :class:`JointCommandCheck`, :class:`JointCommandReader`: the
  simulated hardware side (plant_sim with ``interface:=ros2_control``).
"""

from __future__ import annotations

import math
import time
from array import array
from dataclasses import asdict, dataclass, fields
from typing import Any, Callable, Mapping, Sequence

from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.validate_topic_name import validate_topic_name
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from arc_servo.contract import ABSURD

from .common import Param, ParameterError

__all__ = ['DEFAULT_COMMAND_TOPIC', 'DEFAULT_STATE_TOPIC', 'INTERFACES', 'QOS_HARDWARE', 'REJECT_REASONS',
           'JointCommandCheck', 'JointCommandReader', 'JointCommandWriter', 'JointStateReader', 'JointStateWriter',
           'NoTopic', 'Ros2ControlSetup', 'ros2_control_params']

DEFAULT_STATE_TOPIC = '/joint_states'
"""Where ros2_control's joint_state_broadcaster publishes."""
DEFAULT_COMMAND_TOPIC = '/effort_controller/commands'
"""The command topic of a forward command controller named ``effort_controller``."""
INTERFACES = ('servo', 'ros2_control')
"""plant_sim's ``interface``: the servo topics, or the ros2_control side of the bridge."""
QOS_HARDWARE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
"""Writers of JointState and of the command array: rclcpp's SystemDefaultsQoS, which the
broadcaster and the forward command controllers use (a reliable writer also matches a
best-effort reader, such as the bridge's keep-last-1 state reader)."""
REJECT_REASONS = ('off_clock', 'missing_joint', 'lengths', 'nonfinite', 'stamp_back')
"""Kinds of JointState the bridge drops (its counters, in :class:`JointStateReader`)."""
_OPTION_HELP = {
    'joint': 'name of the joint to drive (in the JointState names; required with the ros2_control interface)',
    'state_topic': 'sensor_msgs/JointState topic of the hardware (joint_state_broadcaster)',
    'command_topic': 'std_msgs/Float64MultiArray command topic (a forward command controller)',
    'joints_in_command': 'number of values in one command (the joints of that controller)',
    'joint_index': 'slot of the joint in the command (0-based; the others are sent as 0.0)',
}


@dataclass(frozen=True)
class Ros2ControlSetup:
    """Which joint of a ros2_control robot the loop drives, and how.

    Attributes:
        joint: Joint name, as in ``JointState.name``.
        state_topic: The JointState topic.
        command_topic: The command topic (``Float64MultiArray``).
        joints_in_command: Values per command message (the controller's joints).
        joint_index: This joint's slot in the command.
        simulated: plant_sim plays the hardware (``arc-servo run --sim``); not a node parameter.
    """

    joint: str = ''
    state_topic: str = DEFAULT_STATE_TOPIC
    command_topic: str = DEFAULT_COMMAND_TOPIC
    joints_in_command: int = 1
    joint_index: int = 0
    simulated: bool = False

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> Ros2ControlSetup:
        """The setup from a node's declared parameters (:func:`ros2_control_params`)."""
        return cls(**{f.name: values[f.name] for f in fields(cls) if f.name != 'simulated'})

    def problem(self) -> tuple[str, str] | None:
        """What makes this setup unusable: (parameter name, message), or None."""
        if not self.joint.strip():
            return 'joint', 'the joint to drive is required (a name in the JointState messages)'
        for name in ('state_topic', 'command_topic'):
            try:
                validate_topic_name(getattr(self, name))
            except Exception as exc:  # noqa: BLE001 - rclpy's InvalidTopicNameException and a TypeError
                return name, f'{getattr(self, name)!r} is not a topic name ({str(exc).splitlines()[0].rstrip(": ")})'
        if self.state_topic == self.command_topic:
            return 'command_topic', f'equals the state topic {self.state_topic}'
        if not 1 <= self.joints_in_command:
            return 'joints_in_command', f'must be >= 1, got {self.joints_in_command}'
        if not 0 <= self.joint_index < self.joints_in_command:
            return 'joint_index', (f'must be in 0..{self.joints_in_command - 1} (joints in the command: '
                                   f'{self.joints_in_command}), got {self.joint_index}')
        return None

    def checked(self, order: int) -> Ros2ControlSetup:
        """This setup, checked for a node driving a plant of ``order`` states.

        Raises:
            ParameterError: :meth:`problem`, or an order JointState cannot carry.
        """
        bad = self.problem()
        if bad is not None:
            raise ParameterError(f'parameter {bad[0]!r}: {bad[1]}')
        if order not in (1, 2):
            raise ParameterError(f"parameter 'plant.order': a JointState carries position and velocity "
                                 f'(x1, x2): order 1 or 2, got {order}')
        return self

    def parameters(self) -> dict[str, Any]:
        """The node parameters of this setup (for the params file)."""
        return {k: v for k, v in asdict(self).items() if k != 'simulated'}


def ros2_control_params() -> list[Param]:
    """Declarations of the :class:`Ros2ControlSetup` parameters (its defaults)."""
    d = Ros2ControlSetup()
    return [Param('joint', d.joint, _OPTION_HELP['joint']),
            Param('state_topic', d.state_topic, _OPTION_HELP['state_topic']),
            Param('command_topic', d.command_topic, _OPTION_HELP['command_topic']),
            Param('joints_in_command', d.joints_in_command, _OPTION_HELP['joints_in_command'], 1, 100000),
            Param('joint_index', d.joint_index, _OPTION_HELP['joint_index'], 0, 99999)]


class _Throttle:
    """One warning per key and second, with its count."""

    def __init__(self, node: Node) -> None:
        self._node = node
        self._last: dict[str, float] = {}

    def warn(self, key: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) > 1.0:
            self._last[key] = now
            self._node.get_logger().warning(text)


def _usable(v: float) -> bool:
    return -ABSURD <= v <= ABSURD          # False for NaN too


class JointStateReader:
    """The named joint's state out of ``JointState`` messages, in the run's time base.

    t = header stamp − start stamp. A message is dropped (counted in :attr:`counts` under one
    of :data:`REJECT_REASONS`, logged at most once a second per reason) when its stamp is
    more than ``tolerance`` from this machine's clock (another clock: sim time, an unsynced
    controller), the joint is not among its names, its position (or non-empty velocity)
    array is not as long as its names, the joint's value is NaN, infinite or beyond
    :data:`arc_servo.contract.ABSURD`, or its stamp is not after the previous one's. A state
    stamped before the start stamp is not forwarded either (:attr:`before_start`: the hardware
    ran before the graph). Without velocities (an empty array), x2 is the difference
    quotient of the position over the interval of the stamps (said once in the log; the
    first such sample only starts it).

    Args:
        node: For logging.
        topic: The JointState topic (in messages).
        joint: The joint's name.
        order: States to return: 1 (position) or 2 (position, velocity).
        tolerance: Largest |stamp − now| accepted (s).

    Attributes:
        counts: Dropped messages per reason.
        before_start: States stamped before t = 0 (not forwarded, not counted as invalid).
        differentiated: States whose velocity came from positions.
        last_t: t of the newest state returned.
    """

    def __init__(self, node: Node, topic: str, joint: str, order: int, tolerance: float) -> None:
        self.node = node
        self.topic = topic
        self.joint = joint
        self.order = order
        self.tolerance_ns = int(tolerance * 1e9)
        self.counts = dict.fromkeys(REJECT_REASONS, 0)
        self.before_start = 0
        self.differentiated = 0
        self.last_t = -math.inf
        self._prev_x1 = math.nan
        self._index = 0
        self._told_no_velocity = False
        self._log = _Throttle(node)

    @property
    def invalid(self) -> int:
        """Messages dropped as invalid so far (every reason)."""
        return sum(self.counts.values())

    def _reject(self, reason: str, detail: str) -> None:
        self.counts[reason] += 1
        self._log.warn(reason, f'dropped JointState on {self.topic}: {detail} ({self.counts[reason]} {reason} so far)')
        return None

    def __call__(self, msg: JointState, t0_ns: int, now_ns: int) -> tuple[float, ...] | None:
        """(t, x1) or (t, x1, x2) of one message, or None (dropped, or not a sample to forward).

        Args:
            msg: The message.
            t0_ns: The start stamp (ROS time, ns).
            now_ns: This node's clock now (ns).
        """
        st = msg.header.stamp
        stamp_ns = st.sec * 1_000_000_000 + st.nanosec
        if abs(now_ns - stamp_ns) > self.tolerance_ns:
            return self._reject('off_clock', f'stamp {stamp_ns * 1e-9:.6f} s is {(stamp_ns - now_ns) * 1e-9:+.3f} s '
                                f'from this machine\'s clock (the hardware on another clock? use_sim_time?)')
        t = (stamp_ns - t0_ns) * 1e-9
        if t < 0.0:
            self.before_start += 1
            self._log.warn('before_start', f'JointState stamped {-t:.3f} s before the start stamp: not forwarded '
                                           f'({self.before_start} so far)')
            return None
        names = msg.name
        i = self._index
        if i >= len(names) or names[i] != self.joint:
            try:
                i = names.index(self.joint)
            except ValueError:
                shown = ', '.join(names[:8]) + (', ...' if len(names) > 8 else '')
                return self._reject('missing_joint', f'no joint {self.joint!r} in [{shown}]')
            self._index = i
        pos, vel = msg.position, msg.velocity
        if len(pos) != len(names):
            return self._reject('lengths', f'{len(pos)} positions for {len(names)} names')
        x1 = pos[i]
        if not _usable(x1):
            return self._reject('nonfinite', f'position of {self.joint!r} is {x1!r}')
        if t <= self.last_t:
            return self._reject('stamp_back', f'stamp t = {t:.6f} s not after the previous one, {self.last_t:.6f} s')
        if self.order == 1:
            out: tuple[float, ...] = (t, x1)
        elif len(vel) == 0:
            if not self._told_no_velocity:
                self._told_no_velocity = True
                self.node.get_logger().warning(
                    f'JointState on {self.topic} carries no velocity: x2 of {self.joint!r} is the difference '
                    'quotient of its positions from now on (said once)')
            if self._prev_x1 != self._prev_x1:         # NaN: the first sample only starts the quotient
                self.last_t, self._prev_x1 = t, x1
                return None
            x2 = (x1 - self._prev_x1) / (t - self.last_t)
            if not _usable(x2):
                return self._reject('nonfinite', f'velocity of {self.joint!r} from positions is {x2!r}')
            self.differentiated += 1
            out = (t, x1, x2)
        elif len(vel) != len(names):
            return self._reject('lengths', f'{len(vel)} velocities for {len(names)} names')
        else:
            x2 = vel[i]
            if not _usable(x2):
                return self._reject('nonfinite', f'velocity of {self.joint!r} is {x2!r}')
            out = (t, x1, x2)
        self.last_t, self._prev_x1 = t, x1
        return out


class JointCommandWriter:
    """Publishes u in its slot of a command array (one preallocated message, no layout).

    Args:
        publisher: An rclpy publisher of ``Float64MultiArray``.
        size: Values per message.
        index: The joint's slot; the others stay 0.0.

    Attributes:
        last: The newest u published (NaN before the first).
    """

    def __init__(self, publisher: Any, size: int, index: int) -> None:
        self.publisher = publisher
        self._msg = Float64MultiArray()
        self._msg.data = array('d', bytes(8 * size))
        self._data = self._msg.data
        self._index = index
        self.last = math.nan

    def publish(self, u: float) -> None:
        """Send one command."""
        self._data[self._index] = u
        self.publisher.publish(self._msg)
        self.last = u


class JointStateWriter:
    """The simulated hardware's JointState: one joint, one message reused every cycle.

    Args:
        publisher: An rclpy publisher of ``JointState``.
        joint: The joint's name.
        order: 1 (position) or 2 (position and velocity).
        t0_ns: The start stamp (ns) when called; the header stamp is t0 + t, the wall time
            of the sample.

    Attributes:
        last: The values of the newest message published.
    """

    def __init__(self, publisher: Any, joint: str, order: int, t0_ns: Callable[[], int | None]) -> None:
        self.publisher = publisher
        self._msg = JointState()
        self._msg.name = [joint]
        self._msg.position = array('d', [0.0])
        self._msg.velocity = array('d', [0.0] * (order - 1))
        self._pos, self._vel = self._msg.position, self._msg.velocity
        self._stamp = self._msg.header.stamp
        self._t0_ns = t0_ns
        self._order = order
        self.last: Sequence[float] = ()

    def publish(self, values: Sequence[float]) -> None:
        """Publish ``(t, x1[, x2])``."""
        ns = (self._t0_ns() or 0) + int(round(values[0] * 1e9))
        self._stamp.sec, self._stamp.nanosec = divmod(ns, 1_000_000_000)
        self._pos[0] = values[1]
        if self._order > 1:
            self._vel[0] = values[2]
        self.publisher.publish(self._msg)
        self.last = values


class JointCommandCheck:
    """Checks the command arrays that reach the simulated hardware; counts and logs the bad ones.

    Args:
        node: For logging.
        topic: The command topic (in messages).
        size: Values expected per message.
        index: The joint's slot.

    Attributes:
        invalid: Messages dropped so far.
    """

    def __init__(self, node: Node, topic: str, size: int, index: int) -> None:
        self.topic = topic
        self.size = size
        self.index = index
        self.invalid = 0
        self._log = _Throttle(node)

    def __call__(self, data: Sequence[float]) -> float | None:
        """The joint's u of one message, or None (counted, logged)."""
        if len(data) != self.size:
            return self.reject(f'{len(data)} values, expected {self.size}')
        u = data[self.index]
        if not _usable(u):
            return self.reject(f'non-finite or absurd value {u!r}')
        return u

    def reject(self, reason: str) -> None:
        """Count and log (throttled) one invalid message; returns None for the caller."""
        self.invalid += 1
        self._log.warn('invalid', f'dropped invalid command on {self.topic}: {reason} ({self.invalid} so far)')
        return None


class JointCommandReader:
    """Takes command arrays from a raw subscription, in the shape of :class:`~arc_servo_ros.hotpath.RawReader`.

    The array carries no stamp, so :meth:`decode` returns ``(NaN, u, t_state)`` with t_state
    the newest state the hardware had published when the command came: all a drive can
    know of which sample a command answers.

    Args:
        subscription: An rclpy subscription (``raw=True``) of ``Float64MultiArray``.
        check: The node's :class:`JointCommandCheck`.
        newest_state: t of the newest state published.
    """

    def __init__(self, subscription: Any, check: JointCommandCheck, newest_state: Callable[[], float]) -> None:
        self.subscription = subscription
        self.check = check
        self._handle = subscription.handle
        self._newest = newest_state

    def take(self) -> tuple[bytes, int] | None:
        """The oldest queued message: (serialized bytes, receive time in ns), or None."""
        with self._handle:
            got = self._handle.take_message(Float64MultiArray, True)
        return None if got is None else (got[0], got[1]['received_timestamp'])

    def decode(self, raw: bytes) -> tuple[float, float, float] | None:
        """``(NaN, u, t_state)`` of one serialized message, or None (counted and logged)."""
        try:
            data = deserialize_message(raw, Float64MultiArray).data
        except Exception:  # noqa: BLE001 - any undecodable bytes: counted as an invalid message
            return self.check.reject(f'undecodable message of {len(raw)} bytes')
        u = self.check(data)
        return None if u is None else (math.nan, u, self._newest())


class NoTopic:
    """Stands for a publisher a node does not have in its configuration: ``publish`` does nothing.

    plant_sim as ros2_control hardware announces no run (progress, done) and publishes no
    timing: the bridge, the plant side of the loop, does.
    """

    def publish(self, _msg: Any) -> None:
        """Drop the message."""
