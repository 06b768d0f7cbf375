"""What a recorded run claims about itself: ``complete``, ``interrupted`` or ``diverged``.

A bag's ``arc_servo.status`` (custom_data) must not claim more than happened. The recorder
sets it when it closes the bag, from what it saw itself, so a bag says the truth also when
the launcher is gone:

* ``complete``: the plant side announced the end of the run (``/servo/done`` with a step
  count ≥ 0);
* ``diverged: WHY; t reached T of D s``: the plant side stopped the loop before the end
  because it blew up (``/servo/done`` = :data:`DONE_DIVERGED`), or the launcher said so;
* ``interrupted: WHY; t reached T of D s``: anything else: a SIGINT, a node that died, a
  killed launcher (its graph gets SIGTERM, ``PR_SET_PDEATHSIG``), a stalled lockstep run.

The launcher, while it lives, knows more than the recorder (which node died, with which
exit code, or that the user pressed Ctrl-C): it writes that into the recorder's
``stop_reason_file`` before it stops the recorder (:func:`write_reason`), and the reason
wins over what the recorder saw. Bags written before this module say ``complete`` whatever
happened; :func:`status_kind` reads every form.
"""

from __future__ import annotations

import math
import signal
from pathlib import Path

__all__ = ['COMPLETE', 'DIVERGED', 'DONE_DIVERGED', 'EXIT_DIVERGED', 'INTERRUPTED', 'KINDS', 'read_reason',
           'run_status', 'status_kind', 'write_reason']

COMPLETE = 'complete'
INTERRUPTED = 'interrupted'
DIVERGED = 'diverged'
KINDS = (COMPLETE, INTERRUPTED, DIVERGED, 'aborted', 'repaired')
"""Status kinds, the word before the first colon (``aborted``: an exception inside an offline
writer; ``repaired``: written by ``arc-servo bag repair``, which cannot know)."""

EXIT_DIVERGED = 3
"""Exit code of a run (``simulate``, ``run``, a plant-side node, the virtual drive) whose closed loop
diverged; its record is written."""

DONE_DIVERGED = -1
"""``/servo/done`` data of a plant side that stopped the loop because it diverged (exit code 3);
otherwise the data is the number of steps made, ≥ 0."""


def run_status(*, done: int | None, t_reached: float, duration: float, reason: str = '',
               stop_signal: int | None = None) -> str:
    """The status a recorder writes when it closes the bag.

    Args:
        done: Data of the ``/servo/done`` message received, None if none arrived.
        t_reached: The newest t of the plant side's samples in the bag (NaN or < 0: none).
        duration: The run's duration (s).
        reason: What the launcher wrote before it stopped the recorder ('' if nothing:
            the run ended normally, or the launcher is gone). ``diverged: ...`` marks a
            divergence, anything else an interruption; a plant side that announced the
            end makes the run complete whatever came after.
        stop_signal: The signal that stopped the recorder, if known.

    Returns:
        ``complete``, or ``interrupted: WHY; t reached T of D s``, or ``diverged: ...``.
    """
    reached = f't reached {t_reached:.3f} of {duration:g} s' if math.isfinite(t_reached) and t_reached >= 0 \
        else f'no plant sample of the {duration:g} s run'
    reason = ' '.join(reason.split())
    if done is not None and done >= 0:
        return COMPLETE               # the plant side reached the end: what came after loses nothing
    if done == DONE_DIVERGED and not reason.startswith(DIVERGED + ':'):
        reason = f'{DIVERGED}: the plant side stopped the loop (it blew up)'
    if reason.startswith(DIVERGED + ':'):
        return f'{reason}; {reached}'
    if reason:
        return f'{INTERRUPTED}: {reason}; {reached}'
    if stop_signal == signal.SIGTERM:
        why = 'the recorder got SIGTERM before the plant side finished (a killed launcher sends it)'
    elif stop_signal == signal.SIGINT:
        why = 'the recorder was stopped (SIGINT) before the plant side finished'
    else:
        why = 'the plant side never announced the end of the run'
    return f'{INTERRUPTED}: {why}; {reached}'


def status_kind(status: str | None) -> str:
    """``complete``, ``interrupted``, ``diverged``, ``aborted``, ``repaired`` or ``unknown``.

    Args:
        status: The bag's ``arc_servo.status`` (None: the bag has none).

    Returns:
        The word before the first colon, if it is one of :data:`KINDS`.
    """
    head = (status or '').split(':', 1)[0].strip()
    return head if head in KINDS else 'unknown'


def write_reason(path: Path, reason: str) -> None:
    """Tell the recorder why the run ends early (the launcher, before it stops the recorder).

    Args:
        path: The recorder's ``stop_reason_file``.
        reason: One line; start it with ``diverged:`` for a divergence.

    Raises:
        OSError: The file cannot be written.
    """
    tmp = path.with_name(path.name + '.tmp')
    tmp.write_text(' '.join(reason.split()) + '\n', 'utf8')
    tmp.replace(path)             # the recorder reads either nothing or the whole line


def read_reason(path: str) -> str:
    """The reason :func:`write_reason` left ('' if none, or no file is configured).

    Args:
        path: The recorder's ``stop_reason_file`` ('' when it has none).

    Returns:
        The reason, or ''.
    """
    if not path:
        return ''
    try:
        return Path(path).read_text('utf8').strip()
    except (OSError, UnicodeDecodeError):
        return ''
