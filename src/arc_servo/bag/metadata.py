"""Keys and values of the bag's ``custom_data``: the run configuration, version, source and status."""

from __future__ import annotations

import importlib
import json
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import BagError

if TYPE_CHECKING:
    from collections.abc import Mapping
    from typing import Any

__all__ = [
    'CONFIG_KEY', 'SIDECAR_FILE', 'SOURCE_KEY', 'STATUS_KEY', 'VERSION_KEY', 'WALL_TIME_KEY', 'make_custom_data',
    'package_version',
]



CONFIG_KEY = 'arc_servo.config'
"""custom_data key of the run configuration (JSON string)."""

VERSION_KEY = 'arc_servo.version'
"""custom_data key of the arc_servo version that wrote the bag."""

SOURCE_KEY = 'arc_servo.source'
"""custom_data key of the producer, e.g. ``'simulate'`` or ``'node_graph'``."""

STATUS_KEY = 'arc_servo.status'
"""custom_data key set by :class:`BagWriter`: ``'complete'`` or ``'aborted: ...'``."""

WALL_TIME_KEY = 'arc_servo.wall_time'
"""custom_data key of the wall time (s) an offline run took (written by :mod:`arc_servo.sim.result_bag`)."""

SIDECAR_FILE = 'arc_servo_custom_data.json'
"""File in the bag folder with the custom_data and topics, written by :class:`BagWriter` at open.

JSON ``{"custom_data": {key: value}, "topics": {name: msgtype}}``, replaced atomically
whenever it changes (open, :meth:`BagWriter.set_custom_data`, :meth:`BagWriter.add_topic`,
close). See :meth:`BagWriter.open` for why it exists; :mod:`arc_servo.bag.repair` reads it.
"""


def package_version() -> str:
    """The installed arc-servo version, stored in every bag's custom_data.

    Returns:
        The distribution's version; without an installed distribution (a source tree on
        the path) the package's ``__version__``, else ``'0+unknown'``.
    """
    try:
        return metadata.version('arc-servo')
    except metadata.PackageNotFoundError:
        package = importlib.import_module('arc_servo')
        return str(getattr(package, '__version__', '0+unknown'))


def _json_default(obj: object) -> object:
    if isinstance(obj, np.generic | np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    msg = f'Object of type {type(obj).__name__} is not JSON serializable.'
    raise TypeError(msg)


def make_custom_data(
    config: Mapping[str, Any],
    *,
    source: str,
    version: str | None = None,
) -> dict[str, str]:
    """Build the arc_servo custom_data entries of a bag.

    Args:
        config: Run configuration, JSON serializable (numpy scalars and arrays
            are converted to lists).
        source: Producer of the bag, e.g. ``'simulate'`` or ``'node_graph'``.
        version: arc_servo version, defaults to the installed one.

    Returns:
        Mapping with :data:`CONFIG_KEY`, :data:`VERSION_KEY`, :data:`SOURCE_KEY`.

    Raises:
        BagError: config is not JSON serializable.

    """
    try:
        text = json.dumps(dict(config), sort_keys=True, default=_json_default)
    except (TypeError, ValueError) as exc:
        msg = f'Run configuration is not JSON serializable: {exc}'
        raise BagError(msg) from exc
    return {
        CONFIG_KEY: text,
        VERSION_KEY: version if version is not None else package_version(),
        SOURCE_KEY: source,
    }


