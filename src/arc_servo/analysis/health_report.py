"""What a bag's ``/diagnostics`` say: the worst level each loop node reported, and why.

``arc-servo analyze`` and ``arc-servo run`` put :func:`diagnostics_summary` into
metrics.json (``diagnostics``) and print :func:`diagnostics_lines`. Bags recorded before
the nodes published ``/diagnostics`` have none: the summary is then None.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..bag.reader import read_messages
from ..contract import TOPIC_ROS_DIAGNOSTICS
from ..health import OK, level_name

__all__ = ['diagnostics_lines', 'diagnostics_summary']


def diagnostics_summary(path: Path | str) -> dict[str, Any] | None:
    """Per status name: windows per level, the worst level, and the first message at it.

    Args:
        path: Bag directory.

    Returns:
        ``{'worst': 'WARN', 'statuses': {name: {'worst', 'windows', 'first': {'t_ns', 'message'}}}}``,
        or None for a bag without ``/diagnostics``.

    Raises:
        BagError: The bag cannot be read.
    """
    msgs = read_messages(path, TOPIC_ROS_DIAGNOSTICS)
    if not msgs:
        return None
    statuses: dict[str, dict[str, Any]] = {}
    worst = OK
    for stamp, array in msgs:
        for st in array.status:
            level = int(st.level[0]) if isinstance(st.level, (bytes, bytearray)) else int(st.level)
            entry = statuses.setdefault(st.name, {'worst_level': OK, 'windows': {}, 'first': None})
            name = level_name(level)
            entry['windows'][name] = entry['windows'].get(name, 0) + 1
            if level > entry['worst_level']:
                entry['worst_level'] = level
                entry['first'] = {'t_ns': int(stamp), 'message': st.message}
            worst = max(worst, level)
    for entry in statuses.values():
        entry['worst'] = level_name(entry.pop('worst_level'))
    return {'worst': level_name(worst), 'statuses': dict(sorted(statuses.items()))}


def diagnostics_lines(summary: dict[str, Any] | None) -> list[str]:
    """Human-readable lines of :func:`diagnostics_summary` (none for a bag without diagnostics)."""
    if summary is None:
        return []
    lines = [f'  /diagnostics: worst level {summary["worst"]}']
    for name, entry in summary['statuses'].items():
        counts = ', '.join(f'{k} {v}' for k, v in entry['windows'].items())
        why = f': {entry["first"]["message"]}' if entry['first'] else ''
        lines.append(f'    {name}: {entry["worst"]} ({counts} windows){why}')
    return lines
