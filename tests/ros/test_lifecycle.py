"""Managed (lifecycle) loop nodes: what each transition does, in-process and on a running graph."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from lifecycle_msgs.msg import State, Transition, TransitionDescription
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from arc_servo.bag import read_bag
from arc_servo.scenario import load_scenario
from arc_servo_ros import introspect, managed
from arc_servo_ros.arc_controller import ArcControllerNode
from arc_servo_ros.common import make_executor
from arc_servo_ros.supervisor import fresh_domain_id

from .graph_procs import raised_divergence_limits


def _state(t: float, x1: float, x2: float) -> bytes:
    m = Float64MultiArray()
    m.layout.dim = [MultiArrayDimension(label='t,x1,x2', size=3, stride=3)]
    m.data = [t, x1, x2]
    return serialize_message(m)


def test_controller_transitions(ros: None) -> None:
    """Inactive: no command, no adaptation; deactivate: safe_u now, estimates kept; cleanup: theta0 again."""
    sc = load_scenario('paper')
    ctrl = ArcControllerNode(parameter_overrides=[Parameter('autostart', value=False),
                                                  Parameter('start_immediately', value=True),
                                                  Parameter('safe_u', value=0.25),
                                                  # the test's states are stamped ahead of the clock: none is stale
                                                  Parameter('stale_timeout', value=10.0)])
    ex = make_executor()
    ex.add_node(ctrl)
    try:
        deadline = time.monotonic() + 5
        while not ctrl.gate.started and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.01)
        assert ctrl._state_machine.current_state[1] == 'unconfigured'     # rclpy keeps the state there
        t0 = ctrl.gate.now()
        for k in range(-5, 400):
            ctrl.refs.add(t0 + k * 1e-3, sc.trajectory.derivatives(t0 + k * 1e-3, 2))
        theta0 = tuple(ctrl.ctrl.theta)
        ctrl.on_state_raw(_state(t0, 0.2, 0.0))
        assert ctrl.computed == 0 and ctrl.inactive_states == 1 and ctrl.out_cmd.last == ()
        ctrl.trigger_configure()
        ctrl.on_state_raw(_state(t0 + 1e-3, 0.2, 0.0))
        assert ctrl.computed == 0                                   # configured is not active
        ctrl.trigger_activate()
        for k in range(2, 40):
            ctrl.on_state_raw(_state(t0 + k * 1e-3, 0.2, 0.0))
        assert ctrl.computed == 38
        adapted = tuple(ctrl.ctrl.theta)
        assert adapted != theta0                                    # the law adapted
        ctrl.trigger_deactivate()
        t_cmd, u, t_state = ctrl.out_cmd.last                       # sent within the transition
        assert u == 0.25 and t_state == t0 + 39 * 1e-3 and t_cmd <= ctrl.gate.now()   # stamped with the clock
        for k in range(40, 60):
            ctrl.on_state_raw(_state(t0 + k * 1e-3, 0.3, 0.1))
        assert ctrl.computed == 38 and tuple(ctrl.ctrl.theta) == adapted     # frozen, kept
        ctrl.trigger_activate()
        ctrl.on_state_raw(_state(t0 + 60e-3, 0.3, 0.1))
        assert ctrl.computed == 39 and ctrl.out_cmd.last[1] != 0.25
        ctrl.trigger_deactivate()
        ctrl.trigger_cleanup()
        assert tuple(ctrl.ctrl.theta) == theta0                     # cleanup: the law from its parameters
        assert ctrl._state_machine.current_state[1] == 'unconfigured'
    finally:
        ex.remove_node(ctrl)
        ctrl.destroy_node()


def _cli(*args: str, timeout: float = 90.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, '-m', 'arc_servo.cli', *args], capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'))


def test_deactivate_and_reactivate_a_running_controller(tmp_path: Path) -> None:
    """`arc-servo lifecycle`: the launcher brought the nodes up; a deactivate sends the safe command
    at once and the plant's watchdog holds it; a re-activate resumes tracking with the kept estimates."""
    domain = str(fresh_domain_id())
    bag = tmp_path / 'bag'
    # While inactive (1 s plus the CLI's start and discovery: 3.7 and 4.1 s in two CI runs) the
    # plant runs open loop on the safe command and drifted past the derived divergence limits
    # (docs/deviations.md row 27): |x2| = 101 > 98 in one run, |e| = 23.8 > 21 in the other, and
    # each exited 3; in a third (a VM 5x slower than usual, on time 0.35) u stayed beyond its
    # limit for over 0.25 s at t = 8.7 s. The pause is this test's own doing, so the limits are
    # ten times the derived ones here; tracking afterwards is judged below.
    raised = raised_divergence_limits()
    run = subprocess.Popen([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'realtime', '--duration', '60',
                            '--domain-id', domain, '--bag', str(bag), '--quiet', '--no-figures',
                            *raised],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'))
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            got = _cli('lifecycle', 'arc_controller', 'get', '--domain-id', domain)
            if got.stdout.strip() == 'active [3]':
                break
            time.sleep(0.5)
        assert got.stdout.strip() == 'active [3]', got.stdout + got.stderr
        assert _cli('lifecycle', 'plant_sim', 'get', '--domain-id', domain).stdout.strip() == 'active [3]'
        time.sleep(4.0)                                              # track a while
        off = _cli('lifecycle', 'arc_controller', 'deactivate', '--domain-id', domain)
        assert off.returncode == 0 and off.stdout.strip() == 'Transitioning successful', off.stderr
        time.sleep(1.0)
        on = _cli('lifecycle', 'arc_controller', 'activate', '--domain-id', domain)
        assert on.returncode == 0, on.stderr
        wrong = _cli('lifecycle', 'arc_controller', 'activate', '--domain-id', domain)    # active already
        assert wrong.returncode == 1 and 'available' in wrong.stderr and 'Traceback' not in wrong.stderr
        out, err = run.communicate(timeout=120)
        assert run.returncode == 0, err + out
    finally:
        if run.poll() is None:
            run.kill()
            run.wait(30)
    data = read_bag(bag)
    cmd = data['/servo/command']
    safe = np.flatnonzero(cmd['u'] == 0.0)               # safety.safe_u of the paper scenario
    assert len(safe) >= 1
    k = safe[0]
    # the safe command answers the newest state, sent within a cycle of the one before it
    assert cmd['t'][k] - cmd['t'][k - 1] < 2e-3 + 1e-3
    after = cmd['t'][k + 1:]
    pause = after[0] - cmd['t'][k]
    assert pause > 0.5                                   # nothing while inactive (about 1 s + CLI time)
    timing = data['/servo/plant/timing']
    in_pause = (timing['t'] > cmd['t'][k] + 0.05) & (timing['t'] < after[0] - 0.05)
    assert in_pause.any() and np.all(timing['safe'][in_pause] == 1.0)    # the watchdog held safe_u
    dg = data['/servo/controller/diagnostics']
    before = dg.data[dg['t'] <= cmd['t_state'][k]][-1]
    resumed = dg.data[dg['t'] > cmd['t_state'][k]][0]     # the first sample computed after the pause
    theta = [i for i, f in enumerate(dg.fields) if f.startswith('theta')]
    # kept estimates: the first adaptation after the pause starts from the values before it,
    # not from theta0 (the run's first sample). That first step is taken on the pause's huge
    # s, so its size measures the pause (a CI run: s = 180 after it, a step of 0.097
    # against 2.8 from theta0): judged against the distance a reset would show.
    first = dg.data[0][theta]
    step = np.max(np.abs(resumed[theta] - before[theta]))
    assert step < 0.2 * np.max(np.abs(resumed[theta] - first)), (step, before[theta], first)
    st, de = data['/servo/state'], data['/servo/desired']
    t = st['t']
    e = np.abs(st['x1'] - np.interp(t, de['t'], de['yd']))
    late = t > after[0] + 3.0
    assert late.any() and np.median(e[late]) < 1e-3      # tracking again, as before the pause


class _Future:
    def __init__(self, result: object | None, delay: float = 0.0) -> None:
        self._result = result
        self._at = time.monotonic() + delay        # a slow node's answer comes this much later

    def done(self) -> bool:
        return self._result is not None and time.monotonic() >= self._at

    def result(self) -> object | None:
        return self._result


class _Client:
    """A service client whose answers are scripted: None is an answer that never comes."""

    def __init__(self, answers: list[object | None], delay: float = 0.0) -> None:
        self.answers = answers
        self.asked = 0
        self.delay = delay

    def service_is_ready(self) -> bool:
        return True

    def call_async(self, _request: object) -> _Future:
        self.asked += 1
        return _Future(self.answers.pop(0) if self.answers else None, self.delay)


class _Idle:
    def spin_once(self, timeout_sec: float) -> None:
        time.sleep(0.001)


@pytest.mark.parametrize(('changes', 'states', 'expected', 'asked'), [
    ([True], [], None, (1, 0)),                                   # answered
    ([False], [], 'configure refused', (1, 0)),                   # refused at once
    ([None], ['inactive'], None, (1, 1)),                         # its answer lost, the node configured
    ([None, True], ['unconfigured'], None, (2, 1)),               # the request lost, asked again
    ([None, False], [None, 'inactive'], None, (2, 2)),            # lost twice: refused as already done
    ([None, False], [None, 'unconfigured'], 'configure refused', (2, 2)),
    ([], [], 'configure not answered within 0.5 s', None),
])
def test_bring_up_survives_a_lost_answer(monkeypatch: pytest.MonkeyPatch, changes: list[bool | None],
                                         states: list[str | None], expected: str | None,
                                         asked: tuple[int, int] | None) -> None:
    """rmw_fastrtps drops a service's response when the server has not matched the client's
    response reader within 100 ms of the request (a benchmark run once waited out the whole
    timeout for a configure): a request not answered is followed by a get_state, and asked again."""
    monkeypatch.setattr(managed, 'ANSWER_WAIT', 0.05)
    ids = {'inactive': State.PRIMARY_STATE_INACTIVE, 'unconfigured': State.PRIMARY_STATE_UNCONFIGURED}
    change = _Client([None if c is None else ChangeState.Response(success=c) for c in changes])
    get = _Client([None if s is None else GetState.Response(current_state=State(id=ids[s])) for s in states])
    failed = managed.request_transition(_Idle(), change, get, 'plant_sim', 'configure',
                                        Transition.TRANSITION_CONFIGURE, 0.5)
    assert (failed is None) if expected is None else expected in failed
    if asked is not None:
        assert (change.asked, get.asked) == asked


class _Session:
    """introspect.Session with scripted service clients, by service suffix."""

    def __init__(self, clients: dict[str, _Client]) -> None:
        self.clients = clients
        self.executor = _Idle()
        self.node = self
        self.spin_time, self.wait = 0.0, 1.0

    def create_client(self, _srv: object, name: str) -> _Client:
        client = self.clients[name.rsplit('/', 1)[1]]
        client.service_name = name
        return client

    def spin(self, seconds: float) -> None:
        time.sleep(seconds)


def test_cli_queries_ask_again_when_an_answer_is_lost(monkeypatch: pytest.MonkeyPatch) -> None:
    """`arc-servo lifecycle` and `param`: a query whose answer was lost is asked again, not
    waited out for 10 s; one never answered is a one-line error naming the service."""
    monkeypatch.setattr(managed, 'ANSWER_WAIT', 0.05)
    active = GetState.Response(current_state=State(id=State.PRIMARY_STATE_ACTIVE, label='active'))
    get = _Client([None, active])
    assert introspect.lifecycle_get(_Session({'get_state': get}), 'arc_controller') == 'active [3]'
    assert get.asked == 2
    with pytest.raises(introspect.IntrospectionError, match='^/arc_controller/get_state did not answer within 0.3 s$'):
        introspect._call(_Session({'get_state': _Client([])}), 'arc_controller', GetState, 'get_state',
                         GetState.Request(), timeout=0.3)


def test_cli_transition_survives_a_lost_answer(monkeypatch: pytest.MonkeyPatch) -> None:
    """`arc-servo lifecycle NODE deactivate`: the node made the transition but its answer was
    lost; the state says it is done, so the CLI succeeds without asking twice."""
    monkeypatch.setattr(managed, 'ANSWER_WAIT', 0.05)
    deactivate = Transition(id=Transition.TRANSITION_DEACTIVATE, label='deactivate')
    available = GetAvailableTransitions.Response(available_transitions=[TransitionDescription(transition=deactivate)])
    inactive = GetState.Response(current_state=State(id=State.PRIMARY_STATE_INACTIVE, label='inactive'))
    clients = {'get_available_transitions': _Client([available]), 'change_state': _Client([None]),
               'get_state': _Client([inactive])}
    assert introspect.lifecycle_set(_Session(clients), 'arc_controller', 'deactivate') == 'Transitioning successful'
    assert (clients['change_state'].asked, clients['get_state'].asked) == (1, 1)
    refused = {'get_available_transitions': _Client([available]), 'change_state': _Client([ChangeState.Response()]),
               'get_state': _Client([GetState.Response(current_state=State(id=3, label='active'))])}
    with pytest.raises(introspect.IntrospectionError, match='^arc_controller: deactivate refused .*; it is active'):
        introspect.lifecycle_set(_Session(refused), 'arc_controller', 'deactivate')


class _Gone(_Client):
    """get_state of a node whose process ended after a shutdown: there until asked, then gone."""

    def __init__(self) -> None:
        super().__init__([])

    def service_is_ready(self) -> bool:
        return self.asked == 0


def test_a_slow_answer_counts_and_a_shutdown_ends_the_node(monkeypatch: pytest.MonkeyPatch) -> None:
    """An answer that comes after the request was sent again still counts (a slow node is not
    asked for ever); a shutdown whose answer was lost is made once the node's services are gone
    (its process ends), not while they stay; every transition the CLI offers has a target state."""
    monkeypatch.setattr(managed, 'ANSWER_WAIT', 0.05)
    active = GetState.Response(current_state=State(id=State.PRIMARY_STATE_ACTIVE, label='active'))
    slow = _Client([active], delay=0.12)               # the first request's answer, after 2.4 waits
    assert introspect.lifecycle_get(_Session({'get_state': slow}), 'arc_controller') == 'active [3]'
    assert slow.asked >= 3
    shutdown = Transition.TRANSITION_ACTIVE_SHUTDOWN
    assert managed.request_transition(_Idle(), _Client([None]), _Gone(), 'plant_sim', 'shutdown', shutdown, 0.3) is None
    stays = managed.request_transition(_Idle(), _Client([None]), _Client([]), 'plant_sim', 'shutdown', shutdown, 0.3)
    assert stays == 'plant_sim: shutdown not answered within 0.3 s'
    assert set(managed._TARGET) == set(introspect.TRANSITIONS)
