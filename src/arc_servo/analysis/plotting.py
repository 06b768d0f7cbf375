"""matplotlib set-up shared by every figure of the package (run figures, comparisons, studies, Monte Carlo).

matplotlib is imported on the first call only, so importing :mod:`arc_servo.analysis`
(or the library at large) never loads it.
"""

from __future__ import annotations

from typing import Any

__all__ = ['pyplot']


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg back-end.

    Returns:
        The ``matplotlib.pyplot`` module.

    Raises:
        ImportError: matplotlib is not installed.
    """
    import matplotlib  # noqa: PLC0415 - keep matplotlib off the import path of the library

    matplotlib.use('Agg')   # files only; never needs a display
    import matplotlib.pyplot as plt  # noqa: PLC0415 - after matplotlib.use: pyplot fixes the backend at import

    return plt
