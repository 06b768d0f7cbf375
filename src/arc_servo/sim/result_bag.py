"""Write an offline run as a rosbag2/MCAP bag with the node graph's topics and layouts.

The bag of :func:`arc_servo.sim.simulate.simulate` is then indistinguishable in form from a
recording of the node graph (same topics, fields, log-time convention), so one set of
tools (:mod:`arc_servo.analysis.metrics`, :mod:`arc_servo.analysis.figures`) analyses both.

Rows, one message per topic and control sample k, log time round(t_k·10⁹) ns:

- ``/servo/desired``: t, y_d, ẏ_d, …, y_d⁽ⁿ⁾
- ``/servo/state``: t, x1 … xn (the sample the controller read)
- ``/servo/command``: t, u, t_state = t
- ``/servo/controller/diagnostics``: t, s, u_a, u_s1, u_s2, ϑ̂ used for u, envelope, ε_eff, stale = 0
- ``/servo/plant/truth``: t, u_applied (u after the actuator limit), w, d_b, Δ (w after u_k was applied)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..bag import BagWriter, get_codec, make_custom_data
from ..bag.metadata import WALL_TIME_KEY
from ..contract import TOPIC_COMMAND, TOPIC_DESIRED, TOPIC_DIAGNOSTICS, TOPIC_STATE, TOPIC_TRUTH, contract
from ..errors import BagError
from .simulate import SimResult

SOURCE = 'simulate'
"""custom_data source of bags written here."""

DIVERGENCE_KEY = 'arc_servo.divergence'
"""custom_data key of a diverged offline run: JSON ``{"diverged_at": t, "diverged_reason": why}``.

Written only when the run diverged: the simulator also stops on a sample it could not
compute, which leaves no trace in the recorded data."""


def _col(a: np.ndarray) -> np.ndarray:
    """One per-sample series as an (N, 1) float64 column."""
    return np.asarray(a, dtype=np.float64)[:, None]


def result_rows(res: SimResult) -> dict[str, np.ndarray]:
    """The (K, fields) float64 rows of every contract topic for a single-plant run.

    Args:
        res: Result of :func:`~arc_servo.sim.simulate.simulate`.

    Returns:
        Topic -> rows in contract field order.

    Raises:
        BagError: A batch result.
    """
    if res.x.ndim != 2:
        raise BagError('only a single-plant result can be written as a bag, not a batch')
    t = res.t[:, None]
    return {
        TOPIC_DESIRED: np.hstack([t, res.xd]),
        TOPIC_STATE: np.hstack([t, res.x]),
        TOPIC_COMMAND: np.hstack([t, _col(res.u), t]),
        TOPIC_DIAGNOSTICS: np.hstack([t, _col(res.s), _col(res.u_a), _col(res.u_s1), _col(res.u_s2),
                                      res.theta, _col(res.envelope), _col(res.eps_eff), np.zeros_like(t)]),
        TOPIC_TRUTH: np.hstack([t, _col(res.u_applied), _col(res.w), _col(res.d_b), _col(res.Delta)]),
    }


def divergence_from_custom_data(custom: Mapping[str, str]) -> dict[str, Any]:
    """The divergence a bag's producer recorded (:data:`DIVERGENCE_KEY`).

    Args:
        custom: The bag's custom_data.

    Returns:
        ``{'diverged_at': t, 'diverged_reason': why}``, or ``{}`` when the bag says nothing
        (a run that did not diverge, or a bag of the node graph).

    Raises:
        BagError: The entry is not the JSON object written here.
    """
    text = custom.get(DIVERGENCE_KEY)
    if text is None:
        return {}
    try:
        entry = json.loads(text)
        return {'diverged_at': float(entry['diverged_at']), 'diverged_reason': entry.get('diverged_reason')}
    except (ValueError, TypeError, KeyError) as exc:
        raise BagError(f'custom_data {DIVERGENCE_KEY} is no divergence record: {text!r} ({exc})') from None


def write_result_bag(res: SimResult, path: Path | str, *, source: str = SOURCE) -> Path:
    """Write an offline run as a rosbag2 (MCAP) bag.

    The configuration (:meth:`~arc_servo.scenario.Scenario.to_dict`) goes into custom_data
    (:func:`~arc_servo.bag.make_custom_data`), with the run's wall time under
    :data:`~arc_servo.bag.WALL_TIME_KEY` so metrics of the bag include timing.

    Args:
        res: Result of :func:`~arc_servo.sim.simulate.simulate`.
        path: Bag directory to create (must not exist).
        source: custom_data source tag.

    Returns:
        The bag path.

    Raises:
        BagError: Path exists, batch result, or writing fails.
    """
    path = Path(path)
    sc = res.scenario
    fields = contract(sc.spec.order, sc.spec.p)
    rows = result_rows(res)
    custom = make_custom_data(sc.to_dict(), source=source)
    custom[WALL_TIME_KEY] = repr(float(res.wall_time))
    if res.extra.get('diverged_at') is not None:
        custom[DIVERGENCE_KEY] = json.dumps({'diverged_at': float(res.extra['diverged_at']),
                                             'diverged_reason': res.extra.get('diverged_reason')})
    stamps = np.round(res.t * 1e9).astype(np.int64).tolist()
    # Encode all messages of a topic at once: the CDR prefix depends only on the labels
    # (arc_servo.bag.MultiArrayCodec), so each message is prefix + one row of little-endian doubles.
    encoded: list[list[bytes]] = []
    for topic, labels in fields.items():
        codec = get_codec(labels)
        data = rows[topic]
        if data.shape[1] != len(labels):   # pragma: no cover - guards result_rows
            raise BagError(f'{topic}: {data.shape[1]} columns for {len(labels)} fields')
        buf = np.empty((len(data), codec.size), np.uint8)
        buf[:, :len(codec.prefix)] = np.frombuffer(codec.prefix, np.uint8)
        buf[:, len(codec.prefix):] = np.ascontiguousarray(data, '<f8').view(np.uint8).reshape(len(data), -1)
        flat = buf.tobytes()
        sz = codec.size
        encoded.append([flat[i * sz:(i + 1) * sz] for i in range(len(data))])
    with BagWriter(path, fields, custom_data=custom) as writer:
        write = writer.write_raw
        names = list(fields)
        # Time order, topics interleaved per sample, as a recording of the loop would be.
        for k, stamp in enumerate(stamps):
            for name, msgs in zip(names, encoded, strict=True):
                write(name, stamp, msgs[k])
    return path
