"""After the run: metrics, loop statistics, figures, the side-by-side comparison, the baseline study, Monte Carlo.

Modules, one job each:

- :mod:`.metrics`: the metrics of one run, the same for an offline result and a bag;
- :mod:`.loopstats`: timing of the node graph's loop, from a bag;
- :mod:`.plotting`: the matplotlib set-up (imported on first use only), used by
- :mod:`.figures`: the figures of one run;
- :mod:`.sidebyside`: ``arc-servo analyze BAG BAG …``, several bags side by side;
- :mod:`.study` (runs the cases) and :mod:`.study_report` (writes tables, figures,
  docs/comparison.md): ``arc-servo compare``, ARC against the baselines;
- :mod:`.montecarlo` (runs the batch, reduces it) and :mod:`.montecarlo_report` (writes
  its files): ``arc-servo montecarlo``; :mod:`.parallel` runs its shards (this process, a
  local process pool or a Dask cluster).

Importing this package does not import matplotlib. Each report module names its own
``SUMMARY_FILE`` (both ``summary.json``); those stay in their modules.
"""

# each module names its public API in its __all__; the package re-exports them (PEP 8's use of import *)
from . import (
    figures,
    loopstats,
    metrics,
    montecarlo,
    montecarlo_report,
    parallel,
    plotting,
    sidebyside,
    study,
    study_report,
)
from .figures import *  # noqa: F403
from .loopstats import *  # noqa: F403
from .metrics import *  # noqa: F403
from .montecarlo import *  # noqa: F403
from .montecarlo_report import *  # noqa: F403
from .parallel import *  # noqa: F403
from .plotting import *  # noqa: F403
from .sidebyside import *  # noqa: F403
from .study import *  # noqa: F403
from .study_report import *  # noqa: F403

__all__ = [
    *figures.__all__, *loopstats.__all__, *metrics.__all__, *montecarlo.__all__, *montecarlo_report.__all__,
    *parallel.__all__, *plotting.__all__, *sidebyside.__all__, *study.__all__, *study_report.__all__,
]
