"""Managed (lifecycle) loop nodes, as ros2_control runs its controllers and hardware.

The loop nodes (plant_sim, servo_driver, the ros2_control bridge, arc_controller) are
``rclpy.lifecycle.LifecycleNode`` s with the standard states and services
(``change_state``, ``get_state``, ``get_available_transitions``; there is no ``ros2
lifecycle`` CLI here: ``arc-servo lifecycle NODE ...``). What each transition means:

- **configure**: the parameters were declared and checked at construction (a node with an
  invalid parameter does not start at all, exit code 2, as before), and its publishers and
  subscriptions exist from then on, so the graph can be matched before anything acts;
  configure therefore always succeeds and only records the state.
- **activate**: the loop acts: the controller computes and sends commands, the plant side
  applies (or forwards to the drive) the commands it gets.
- **deactivate**: the actuator gets the safe command at once (the plant side applies or
  sends ``safety.safe_u``; the controller sends one command ``safe_u`` answering the newest
  state), the controller's adaptation is frozen and its estimates are kept for a later
  activate. The plant's physics, its state and the reference go on.
- **cleanup** (from inactive): the controller starts again from ϑ̂(0); the others have
  nothing to release.
- **shutdown**: as deactivate, then the node's process ends (exit code 0).

``autostart`` (default true) configures and activates a node by itself at start-up, so a
node started by hand behaves as before; ``arc-servo run`` sets it false and drives the
transitions (:mod:`arc_servo_ros.monitor`).
"""

from __future__ import annotations

import time
from typing import Any, Iterable

from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from .common import Param

__all__ = ['ANSWER_WAIT', 'ManagedLoopNode', 'bring_up', 'lifecycle_params', 'request_transition']



def lifecycle_params() -> list[Param]:
    """``autostart``: configure and activate without a manager."""
    return [Param('autostart', True, 'configure and activate at start-up without a lifecycle manager (a node '
                  'started by hand); arc-servo run sets false and drives the transitions')]


class ManagedLoopNode(LifecycleNode):
    """A lifecycle node whose loop acts only while active.

    Subclasses call :meth:`start_managed` at the end of their constructor and override
    :meth:`on_loop_activate`, :meth:`on_loop_deactivate` and :meth:`on_loop_cleanup`.

    Attributes:
        active: The loop may act (state ``active``).
        shut_down: A shutdown transition happened: the node's loop ends.
    """

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.active = False
        self.shut_down = False

    def start_managed(self, autostart: bool) -> None:
        """Configure and activate now if ``autostart``; else wait in ``unconfigured`` for a manager."""
        if autostart:
            self.trigger_configure()
            self.trigger_activate()

    # -- hooks for the subclasses ------------------------------------------------
    def on_loop_activate(self) -> None:
        """The loop starts acting."""

    def on_loop_deactivate(self) -> None:
        """The loop stops acting: send or apply the safe command now."""

    def on_loop_cleanup(self) -> None:
        """Back to the configured start (inactive → unconfigured)."""

    # -- rclpy.lifecycle callbacks -------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Parameters are checked and endpoints made at construction: nothing left to do."""
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Let the loop act."""
        self.active = True
        self.on_loop_activate()
        self.get_logger().info('activated')
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop acting: the safe command goes out within this call."""
        self.active = False
        self.on_loop_deactivate()
        self.get_logger().info('deactivated')
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Forget what the loop learnt (the controller's estimates)."""
        self.on_loop_cleanup()
        self.get_logger().info('cleaned up')
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop acting and end the node's loop."""
        if self.active:
            self.active = False
            self.on_loop_deactivate()
        self.shut_down = True
        self.get_logger().info('shut down by its manager')
        return TransitionCallbackReturn.SUCCESS


ANSWER_WAIT = 2.0
"""Seconds a lifecycle or parameter client waits for one answer before it asks again
(:func:`request_transition`: first for the node's state)."""
_TARGET = {'configure': State.PRIMARY_STATE_INACTIVE, 'activate': State.PRIMARY_STATE_ACTIVE,
           'deactivate': State.PRIMARY_STATE_INACTIVE, 'cleanup': State.PRIMARY_STATE_UNCONFIGURED,
           'shutdown': State.PRIMARY_STATE_FINALIZED}


def _answer(executor: Any, future: Any, until: float) -> Any:
    """The service's answer, or None if none came before ``until`` (monotonic)."""
    while not future.done() and time.monotonic() < until:
        executor.spin_once(timeout_sec=0.05)
    return future.result() if future.done() else None


def bring_up(node: Any, executor: Any, names: Iterable[str], timeout: float = 20.0) -> str | None:
    """Configure, then activate, the named managed nodes (the launcher's monitor does this).

    Each transition is :func:`request_transition`, which survives a lost answer.

    Args:
        node: A node of the caller's (for the service clients).
        executor: The executor serving ``node``.
        names: Node names, in the order to bring them up.
        timeout: Seconds for each node's lifecycle service to appear and answer.

    Returns:
        None when every node is active, else what failed (one line).
    """
    for transition, tid in (('configure', Transition.TRANSITION_CONFIGURE),
                            ('activate', Transition.TRANSITION_ACTIVATE)):
        for name in names:
            change = node.create_client(ChangeState, f'/{name}/change_state')
            get = node.create_client(GetState, f'/{name}/get_state')
            try:
                failed = request_transition(executor, change, get, name, transition, tid, timeout)
            finally:
                node.destroy_client(change)
                node.destroy_client(get)
            if failed is not None:
                return failed
    return None


def request_transition(executor: Any, change: Any, get: Any, name: str, transition: str, tid: int,
                       timeout: float) -> str | None:
    """Ask a managed node for one transition and wait until it is made.

    An answer can be lost: rmw_fastrtps drops a service's response when the server has not
    matched the client's response reader within 100 ms of the request ("failed to send
    response (timeout)" in the node's log; seen once in a benchmark, which then waited out the
    whole timeout). So a request not answered within :data:`ANSWER_WAIT` is followed by a
    ``get_state``: the transition is done if the node is in its target state (after a
    shutdown: if its services are gone, since its process ends), else it is asked again (a
    repeated transition the node already made is refused, and judged by its state too).

    Args:
        executor: The executor serving the clients' node.
        change: Client of the node's ``change_state``.
        get: Client of the node's ``get_state``.
        name: The node's name (for the message).
        transition: Its label: configure, activate, deactivate, cleanup or shutdown.
        tid: Its id (shutdown has one per state it leaves: from ``get_available_transitions``).
        timeout: Seconds for the services to appear and the transition to be made.

    Returns:
        None when the node made the transition, else what failed (one line).
    """
    end = time.monotonic() + timeout
    while not (change.service_is_ready() and get.service_is_ready()):
        if time.monotonic() >= end:
            return f'{name}: no lifecycle services /{name}/change_state, /{name}/get_state within {timeout:g} s'
        executor.spin_once(timeout_sec=0.05)
    refused = f'{name}: {transition} refused (see its log)'
    asked = 0
    while time.monotonic() < end:
        asked += 1
        request = ChangeState.Request(transition=Transition(id=tid, label=transition))
        answer = _answer(executor, change.call_async(request), min(end, time.monotonic() + ANSWER_WAIT))
        if answer is not None and (answer.success or asked == 1):
            return None if answer.success else refused
        state = _answer(executor, get.call_async(GetState.Request()), min(end, time.monotonic() + ANSWER_WAIT))
        if state is not None and state.current_state.id == _TARGET[transition]:
            return None                 # done: the answer to an earlier request was lost
        if state is None and transition == 'shutdown' and not get.service_is_ready():
            return None                 # its services are gone: the process ended, as a shutdown does
        if answer is not None:          # a repeated request refused, and the node is not there
            return refused
    return f'{name}: {transition} not answered within {timeout:g} s'
