"""Write an offline run as a rosbag2/MCAP bag with the node graph's topics and layouts.

The bag of :func:`arc_servo.simulate.simulate` is then indistinguishable in form from a
recording of the node graph (same topics, fields, log-time convention), so one set of
tools (:mod:`arc_servo.metrics`, :mod:`arc_servo.figures`) analyses both.

Rows, one message per topic and control sample k, log time round(t_k·10⁹) ns:

- ``/servo/desired``: t, y_d, ẏ_d, …, y_d⁽ⁿ⁾
- ``/servo/state``: t, x1 … xn (the sample the controller read)
- ``/servo/command``: t, u, t_state = t
- ``/servo/controller/diagnostics``: t, s, u_a, u_s1, u_s2, ϑ̂ used for u, envelope
- ``/servo/plant/truth``: t, u_applied (u after the actuator limit), w, d_b, Δ (w after u_k was applied)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..bag import BagWriter, get_codec, make_custom_data
from ..contract import (
    TOPIC_COMMAND,
    TOPIC_DESIRED,
    TOPIC_DIAGNOSTICS,
    TOPIC_STATE,
    TOPIC_TRUTH,
    contract,
)
from ..errors import BagError
from ..analysis.metrics import WALL_TIME_KEY
from .simulate import SimResult

SOURCE = 'simulate'
"""custom_data source of bags written here."""


def result_rows(res: SimResult) -> dict[str, np.ndarray]:
    """The (K, fields) float64 rows of every contract topic for a single-plant run.

    Args:
        res: Result of :func:`~arc_servo.simulate.simulate`.

    Returns:
        Topic -> rows in contract field order.

    Raises:
        BagError: A batch result.
    """
    if res.x.ndim != 2:
        raise BagError('only a single-plant result can be written as a bag, not a batch')
    t = res.t[:, None]
    col = lambda a: np.asarray(a, dtype=np.float64)[:, None]  # noqa: E731
    return {
        TOPIC_DESIRED: np.hstack([t, res.xd]),
        TOPIC_STATE: np.hstack([t, res.x]),
        TOPIC_COMMAND: np.hstack([t, col(res.u), t]),
        TOPIC_DIAGNOSTICS: np.hstack([t, col(res.s), col(res.u_a), col(res.u_s1), col(res.u_s2),
                                      res.theta, col(res.envelope), np.zeros_like(t)]),
        TOPIC_TRUTH: np.hstack([t, col(res.u_applied), col(res.w), col(res.d_b), col(res.Delta)]),
    }


def write_result_bag(res: SimResult, path: Path | str, *, source: str = SOURCE) -> Path:
    """Write an offline run as a rosbag2 (MCAP) bag.

    The configuration (:meth:`~arc_servo.scenario.Scenario.to_dict`) goes into custom_data
    (:func:`~arc_servo.bag.make_custom_data`), with the run's wall time under
    :data:`~arc_servo.metrics.WALL_TIME_KEY` so metrics of the bag include timing.

    Args:
        res: Result of :func:`~arc_servo.simulate.simulate`.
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
    stamps = np.round(res.t * 1e9).astype(np.int64).tolist()
    # Encode all messages of a topic at once: the CDR prefix depends only on the labels
    # (bag.MultiArrayCodec), so each message is prefix + one row of little-endian doubles.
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
            for name, msgs in zip(names, encoded):
                write(name, stamp, msgs[k])
    return path
