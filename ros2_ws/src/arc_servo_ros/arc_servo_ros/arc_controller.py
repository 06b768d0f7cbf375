"""arc_controller: the ARC law (13)–(18) of the arc_servo library behind the servo topics.

``controller.type`` selects the law (``arc``, or the baselines ``pid`` and ``inverse`` of
:mod:`arc_servo.control.baselines`, with their ``pid.*`` / ``inverse.*`` parameters); the same
library objects run in the offline simulator.

The node knows only what Assumption 5 allows: the state, the reference, the plant
structure (order, Y_i) and the parameter bounds; never /servo/plant/truth. It does not
know whether the plant is plant_sim, a hardware driver or a bag player.

Trigger: by default the law runs on each state's arrival (``trigger: state``), so the
command leaves within the computation time instead of waiting up to a period for a
free-running timer; ``trigger: timer`` runs it on a timer for comparison. As a process of
its own (``main``) with ``trigger: state``, the node blocks on a wait set and takes its
messages itself (:mod:`arc_servo_ros.hotpath`): in realtime woken by a state and nothing
else, the reference samples that came meanwhile taken after the command is out (before it
only when the buffer does not reach past the state); in lockstep woken by a state or a
reference sample (a state may wait for its sample). Command and diagnostics are published
as pre-serialized CDR. The executor only serves the start stamp and the parameter
services, at 20 Hz. In a shared executor (tests), or with ``trigger: timer``, the
subscriptions' callbacks do the same work.

QoS (realtime): the state reader keeps only the newest sample and, like the reference
reader, is best effort: a controller that falls behind computes on the present state, and
a lost sample costs one cycle instead of holding back every later one until a reliable
repair (see common.QOS_LATEST). Nothing is computed before the start stamp (t = 0) is known
(realtime; in lockstep the state's own t is the time base).

Reference: /servo/desired samples are buffered by their own time stamps and the sample at
the state's t is used (linear interpolation between the two neighbours when t falls
between grid points). If the newest sample is older than t, it is extrapolated with its
derivatives and counted as ``desired_late``.

Stale inputs (realtime): a state whose stamp is older than ``stale_timeout`` when it is
processed (the controller or the link stalled), or a reference extrapolated more
than ``stale_timeout`` past the newest sample (the trajectory node died or lags), is
flagged in the diagnostics' ``stale`` field (bits STALE_STATE, STALE_DESIRED), counted,
logged with throttling, and the law runs with ``adapt=False``: the command is still
computed, but the estimates are not integrated over data that no longer describes the
loop. They stay in Ω in any case (the projection, P1). Without a state at all, or with
a reference that would have to be extrapolated more than ``max_extrapolation``, the node
sends nothing, and the plant side's watchdog goes safe.

Resume: with ``resume_file`` set (the launcher sets it per run), the node checkpoints ϑ̂
to that file every 0.1 s (atomically: write, then rename), and an instance that finds the
file at start-up (a respawn after a crash) takes the estimates over, projected into Ω,
instead of starting again from ϑ̂(0), far from the adapted values (``arc`` law only). A
file, not a latched topic: transient-local history dies with the publisher that crashed.
"""

from __future__ import annotations

import json
import math
from bisect import bisect_left
from collections import deque
from pathlib import Path
from typing import Any, Callable, Sequence

from std_msgs.msg import Float64MultiArray

from arc_servo.contract import (
    STALE_DESIRED,
    STALE_STATE,
    TOPIC_COMMAND,
    TOPIC_DESIRED,
    TOPIC_DIAGNOSTICS,
    TOPIC_STATE,
    command_fields,
    desired_fields,
    diagnostics_fields,
    state_fields,
)
from arc_servo.control.factory import ControllerParts, make_controller
from arc_servo.errors import ModelError, ScenarioError
from arc_servo.health import Window
from arc_servo.scenario import (
    parse_bounds,
    parse_controller,
    parse_controller_type,
    parse_inverse,
    parse_pid,
    parse_plant_spec,
)

from .common import (
    QOS_CONTROL,
    QOS_LATEST,
    QOS_PUBLISH,
    QOS_REFERENCE,
    QOS_REFERENCE_LIVE,
    LogThrottle,
    Param,
    StartGate,
    Validator,
    declare,
    make_executor,
    nest,
    run_node,
    spin_until,
)
from .diagnostics import DiagnosticsPublisher, LoopWindow, diagnostics_params
from .hotpath import FileWriter, RawReader, RawWriter, serve_loop
from .managed import ManagedLoopNode, lifecycle_params
from .params import common_params, scenario_error, section_params


class ReferenceBuffer:
    """Recent reference samples, looked up by time.

    Args:
        n: Plant order (each sample holds y_d … y_d⁽ⁿ⁾).
        size: Samples kept.
    """

    def __init__(self, n: int, size: int = 2000) -> None:
        self.n = n
        self.t: deque[float] = deque(maxlen=size)
        self.v: deque[Sequence[float]] = deque(maxlen=size)

    def add(self, t: float, values: Sequence[float]) -> None:
        """Append a sample (times increase)."""
        self.t.append(t)
        self.v.append(tuple(values))

    def _taylor(self, idx: int, h: float) -> tuple[float, ...]:
        """Extrapolate sample ``idx`` by h seconds with its derivatives (the highest held)."""
        v = self.v[idx]
        out = []
        for i in range(self.n + 1):
            acc, fact = 0.0, 1.0
            for k in range(self.n + 1 - i):
                if k:
                    fact *= k
                acc += v[i + k] * h ** k / fact
            out.append(acc)
        return tuple(out)

    def newest(self) -> float:
        """Time of the newest sample (−inf if empty)."""
        return self.t[-1] if self.t else -math.inf

    def at(self, t: float, tol: float) -> tuple[tuple[float, ...] | None, bool]:
        """Reference at t.

        Args:
            t: Time wanted.
            tol: Two times closer than this are the same sample.

        Returns:
            (values, extrapolated); values is None when the buffer is empty.
        """
        if not self.t:
            return None, False
        ts = self.t
        if t > ts[-1] + tol:
            return self._taylor(-1, t - ts[-1]), True
        if t < ts[0] - tol:
            return self._taylor(0, t - ts[0]), True     # older than the buffer holds
        i = bisect_left(ts, t - tol)
        if i >= len(ts):
            i = len(ts) - 1
        if abs(ts[i] - t) <= tol:
            return tuple(self.v[i]), False
        t0, t1 = ts[i - 1], ts[i]
        a = (t - t0) / (t1 - t0)
        v0, v1 = self.v[i - 1], self.v[i]
        return tuple(x0 + a * (x1 - x0) for x0, x1 in zip(v0, v1, strict=True)), False


class ArcControllerNode(ManagedLoopNode):
    """ARC controller node (see the module docstring).

    Keyword arguments go to rclpy's Node; a ParameterError at construction means
    an invalid parameter (the message names it).
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('arc_controller', **kwargs)
        self.log_every = LogThrottle()
        values = declare(self, common_params() + [
            Param('trigger', 'state', 'state: compute on each state arrival; timer: on a timer',
                  choices=('state', 'timer')),
            Param('resume_file', '', 'checkpoint of the estimates, written every 0.1 s and read at '
                  'start-up: a respawned instance resumes from it ("": none)'),
            Param('max_extrapolation', 0.05, 'realtime: a reference older than this is not extrapolated '
                  'further: no command (the plant side goes safe) instead of one for a made-up y_d (s)',
                  1e-3, 10.0),
            Param('stale_timeout', 0.005, 'realtime: a state older than this, or a reference '
                  'extrapolated further than this, is stale: flagged, and no adaptation (s)', 1e-4, 10.0),
            Param('safe_u', 0.0, 'the command sent on deactivate (the plant side\'s safety.safe_u)', -1e12, 1e12),
        ] + lifecycle_params() + section_params('plant', only=('order', 'regressors')) + section_params('bounds')
            + section_params('controller') + section_params('pid') + section_params('inverse')
            + diagnostics_params())
        self.mode = values['mode']
        self.trigger = values['trigger']
        self.stale_timeout = values['stale_timeout']
        self.max_extrapolation = values['max_extrapolation']
        self.safe_u = values['safe_u']
        self.last_state_t = math.nan      # the newest state seen: what the deactivate command answers
        self.reference_lost = 0
        self.resume_file = Path(values['resume_file']) if values['resume_file'] else None
        self.resumed_from: float | None = None
        self.last_est_t = -math.inf
        self.checkpoints: FileWriter | None = None     # the resume file's writer, from the first checkpoint
        self.stale_state = 0
        self.stale_desired = 0
        try:
            spec = parse_plant_spec(nest(values, 'plant'), with_disturbance=False)
            bounds = parse_bounds(nest(values, 'bounds'), spec.p)
            ct = nest(values, 'controller')
            cfg = parse_controller(ct, bounds)
            kind = parse_controller_type(ct)
            parts = ControllerParts(spec, bounds, cfg, kind,
                                    pid=parse_pid(nest(values, 'pid')) if kind == 'pid' else None,
                                    inverse=parse_inverse(nest(values, 'inverse'), bounds)
                                    if kind == 'inverse' else None)
        except ScenarioError as exc:
            raise scenario_error(exc) from None
        try:
            self.ctrl = make_controller(parts)
            self.parts = parts                # cleanup builds the law again from them
        except ModelError as exc:
            raise scenario_error(ScenarioError('controller.type', str(exc))) from None
        self.controller_type = kind
        self.n, self.p = spec.order, spec.p
        self.tol = 1e-6 * cfg.period
        self.refs = ReferenceBuffer(self.n)
        self.pending_state: deque[tuple[float, ...]] = deque(maxlen=64)
        self.latest_state: tuple[float, ...] | None = None
        self.desired_late = 0
        self.no_reference = 0
        self.before_start = 0
        self.failed = 0
        self.inactive_states = 0
        self.outside_envelope = 0       # samples with |s| above the Theorem-1 envelope
        self.last_eps_eff = math.nan
        self.window = LoopWindow(cfg.period)
        self._diag_prev = (0, 0)
        self.computed = 0
        self.v_state = Validator(self, TOPIC_STATE, state_fields(self.n))
        self.v_desired = Validator(self, TOPIC_DESIRED, desired_fields(self.n))
        self.pub_cmd = self.create_publisher(Float64MultiArray, TOPIC_COMMAND, QOS_PUBLISH)
        self.out_cmd = RawWriter(self.pub_cmd, command_fields())
        self.out_diag = RawWriter(self.create_publisher(Float64MultiArray, TOPIC_DIAGNOSTICS, QOS_PUBLISH),
                                  diagnostics_fields(self.p))
        self.has_estimates = hasattr(self.ctrl, 'set_estimates')   # the arc law (the PID has none)
        if self.resume_file is not None and self.has_estimates and self.resume_file.exists():
            self._resume()
        self.states = RawReader(self.create_subscription(
            Float64MultiArray, TOPIC_STATE, self.on_state_raw,
            QOS_LATEST if self.mode == 'realtime' else QOS_CONTROL, raw=True), self.v_state)
        self.desired = RawReader(self.create_subscription(
            Float64MultiArray, TOPIC_DESIRED, self.on_desired_raw,
            QOS_REFERENCE_LIVE if self.mode == 'realtime' else QOS_REFERENCE, raw=True), self.v_desired)
        self.diagnostics = DiagnosticsPublisher(self, values, self._diagnostics_window)
        self.gate = StartGate(self, self.on_start, values['start_immediately'], values['wait_matched'])
        self.start_managed(values['autostart'])

    def _diagnostics_window(self, seconds: float) -> tuple[Window, dict[str, str]]:
        """Counters of the last diagnostics window (arc_servo_ros.diagnostics)."""
        window = self.window.close(seconds, self.gate.started,
                                   {'cycles': self.computed, 'invalid': self.v_state.invalid + self.v_desired.invalid,
                                    'stale': self.stale_state + self.stale_desired,
                                    'outside_envelope': self.outside_envelope},
                                   realtime=self.mode == 'realtime', check_rate=False)
        now = (self.reference_lost, self.failed)
        d = [a - b for a, b in zip(now, self._diag_prev, strict=True)]
        self._diag_prev = now
        return window, {'lifecycle': 'active' if self.active else 'not active', 'law': self.controller_type,
                        'eps_eff': f'{self.last_eps_eff:.6g}', 'states_while_inactive': str(self.inactive_states),
                        'no_reference': str(d[0]), 'law_failures': str(d[1]), 'computed': str(self.computed)}

    def on_start(self) -> None:
        """Timer trigger: start the timer at the control period."""
        self.get_logger().info(f'start: {self.controller_type} law, trigger {self.trigger}, '
                               f't = {self.gate.now():.3f} s')
        if self.trigger == 'timer':
            self.create_timer(self.ctrl.config.period, self.on_timer)

    def _resume(self) -> None:
        """Take over the estimates an earlier instance checkpointed (a bad file: start from ϑ̂(0))."""
        try:
            saved = json.loads(self.resume_file.read_text())
            if saved.get('law') != self.controller_type:
                raise ValueError(f"checkpoint of the {saved.get('law')!r} law")
            theta = self.ctrl.set_estimates([float(v) for v in saved['theta']])
            self.resumed_from = float(saved['t'])
        except (OSError, ValueError, KeyError, TypeError, ModelError) as exc:
            self.get_logger().error(f'cannot resume from {self.resume_file}: {exc}; starting from theta0')
            return
        self.get_logger().warning(f'resumed the estimates an earlier instance had at '
                                  f't = {self.resumed_from:.3f} s: {[round(v, 4) for v in theta]}')

    def _checkpoint(self, t: float) -> None:
        """Hand ϑ̂ to the resume file's writer (a thread: no I/O in the 1 kHz path)."""
        if self.checkpoints is None:
            self.checkpoints = FileWriter(self.resume_file)
        elif self.checkpoints.error is not None:
            self.get_logger().error(f'cannot write the estimates checkpoint ({self.checkpoints.error}); '
                                    'checkpoints off')
            self.resume_file = None
            return
        self.checkpoints.submit(json.dumps({'t': t, 'law': self.controller_type, 'theta': list(self.ctrl.theta)}))

    def destroy_node(self) -> None:
        """Write the last checkpoint handed over, then destroy the node."""
        if self.checkpoints is not None:
            self.checkpoints.close()
        super().destroy_node()

    def on_desired_raw(self, raw: bytes) -> None:
        """Buffer a serialized reference sample; in lockstep it may release a waiting state."""
        data = self.desired.decode(raw)
        if data is None:
            return
        self.refs.add(data[0], data[1:])
        while self.pending_state and self.refs.newest() >= self.pending_state[0][0] - self.tol:
            self.compute(self.pending_state.popleft())

    def on_state_raw(self, raw: bytes) -> None:
        """A serialized state sample: compute now (trigger 'state') or keep it for the timer."""
        data = self.states.decode(raw)
        if data is None:
            return
        state = tuple(data)
        self.last_state_t = state[0]
        if self.trigger == 'timer':
            self.latest_state = state
        elif self.mode == 'lockstep' and self.refs.newest() < state[0] - self.tol:
            self.pending_state.append(state)     # its reference is on the way
        else:
            self.compute(state)

    def on_timer(self) -> None:
        """Timer trigger: use the newest state, once."""
        if self.latest_state is not None:
            state, self.latest_state = self.latest_state, None
            self.compute(state)

    def on_loop_deactivate(self) -> None:
        """Deactivate: one command ``safe_u`` answering the newest state; the estimates stay as they are."""
        t_cmd = self.last_state_t if self.mode == 'lockstep' else self.gate.now()
        if self.gate.started and self.last_state_t == self.last_state_t:     # not NaN: a state was seen
            self.out_cmd.publish((t_cmd, self.safe_u, self.last_state_t))

    def on_loop_cleanup(self) -> None:
        """Cleanup: the law again from its parameters, ϑ̂ back to ϑ̂(0)."""
        self.ctrl = make_controller(self.parts)

    def compute(self, state: tuple[float, ...]) -> None:
        """Run the ARC law for one state sample and publish command and diagnostics."""
        if not self.active:            # managed and not active: no command, no adaptation
            self.inactive_states += 1
            return
        if self.mode == 'realtime' and not self.gate.started:
            # A late joiner (a respawn) can see states before the latched start stamp: until
            # t = 0 is known its clock is not the loop's, so it would stamp commands with
            # wall time and judge every state's age wrong. (Lockstep never reads the clock
            # here, and its step 0 may arrive before the stamp: dropping it stalled the run.)
            self.before_start += 1
            if self.log_every('before start'):
                self.get_logger().warning(f'state before the start stamp: no command ({self.before_start} so far)')
            return
        t_s = state[0]
        xd, extrapolated = self.refs.at(t_s, self.tol)
        if xd is None:
            self.no_reference += 1                # before the first reference sample
            return
        stale = 0
        if extrapolated:
            self.desired_late += 1
            if self.mode == 'lockstep' and self.desired_late == 1:
                self.get_logger().warning(f'reference for t={t_s} not received; extrapolated '
                                          '(the run is no longer equal to the offline simulator)')
            ahead = t_s - self.refs.newest()
            if self.mode == 'realtime' and ahead > self.max_extrapolation:
                # A Taylor step this long makes y_d up (seen: a starved controller 0.3 s
                # behind its reference queue drove the loop into oscillation): send nothing.
                self.reference_lost += 1
                if self.log_every('no reference'):
                    self.get_logger().error(f'no reference within {ahead:.3f} s of t={t_s:.4f}: no command '
                                            f'({self.reference_lost} so far)')
                return
            if self.mode == 'realtime' and ahead > self.stale_timeout:
                stale |= STALE_DESIRED
                self.stale_desired += 1
        if self.mode == 'realtime':
            age = self.gate.now() - t_s
            if age > self.stale_timeout:
                stale |= STALE_STATE
                self.stale_state += 1
        if stale and self.log_every('stale'):
            what = ' and '.join(w for bit, w in ((STALE_STATE, 'state'), (STALE_DESIRED, 'reference'))
                                if stale & bit)
            self.get_logger().warning(
                f'stale {what} at t={t_s:.4f}: no adaptation on it '
                f'({self.stale_state} stale states, {self.stale_desired} stale references so far)')
        try:
            out = self.ctrl.step(t_s, state[1:], xd, adapt=not stale)
        except (OverflowError, FloatingPointError, ZeroDivisionError, ValueError) as exc:
            # A finite but extreme state (e.g. exp(-x1) overflowing in a regressor): no
            # command rather than a crash; the plant side holds or goes safe.
            self.failed += 1
            if self.log_every('law failed'):
                self.get_logger().error(f'control law failed at t={t_s} for state {state[1:]!r}: '
                                        f'{type(exc).__name__}: {exc} ({self.failed} so far)')
            return
        t_cmd = t_s if self.mode == 'lockstep' else self.gate.now()
        self.out_cmd.publish((t_cmd, out.u, t_s))
        self.out_diag.publish((t_s, out.s, out.u_a, out.u_s1, out.u_s2, *out.theta, out.envelope, out.eps_eff,
                               float(stale)))
        self.computed += 1
        if abs(out.s) > out.envelope:       # False for a law without an envelope (NaN)
            self.outside_envelope += 1
        self.last_eps_eff = out.eps_eff
        if self.resume_file is not None and self.has_estimates and t_s - self.last_est_t >= 0.1:
            self.last_est_t = t_s
            self._checkpoint(t_s)


    def spin_polling(self, stop: Callable[[], bool]) -> None:
        """Process mode: block on the state and reference readers, compute, publish; until ``stop()``.

        Args:
            stop: True once SIGINT/SIGTERM arrived.
        """
        if self.trigger == 'timer':          # the comparison trigger keeps the executor
            executor = make_executor()
            executor.add_node(self)
            spin_until(executor, lambda: stop() or self.shut_down)
            executor.remove_node(self)
            return

        def take_references() -> None:
            while (got := self.desired.take()) is not None:
                self.on_desired_raw(got[0])

        if self.mode == 'lockstep':
            def take() -> None:
                # the reference first: a state's sample may have come in the same burst, and
                # a state held for its reference is computed when the sample comes
                take_references()
                while (got := self.states.take()) is not None:
                    self.on_state_raw(got[0])

            serve_loop(self, [self.states.subscription, self.desired.subscription], stop, take)
            return
        margin = 2 * self.ctrl.config.period

        def take_realtime() -> None:
            # Woken by a state and nothing else: the reference samples (published `preview`
            # ahead, in bursts) are taken after the command is out, off the state -> command
            # path. Waking for each burst as well cost 100 waits a second (~45 µs of CPU
            # each here, 2026-12-15). They are taken first only when the buffer does not
            # reach past the newest state (the start, or a trajectory that fell behind).
            if not self.refs.newest() >= self.last_state_t + margin:      # (NaN before the first state)
                take_references()
            while (got := self.states.take()) is not None:
                self.on_state_raw(got[0])
            take_references()

        serve_loop(self, [self.states.subscription], stop, take_realtime, taken=[self.desired.subscription])


def main(args: list[str] | None = None) -> int:
    """Console script ``arc_controller``."""
    return run_node(ArcControllerNode, args, polling=True)


if __name__ == '__main__':
    raise SystemExit(main())
