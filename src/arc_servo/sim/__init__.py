"""Simulation without ROS: one plant or a batch, and a result written as a bag.

- :mod:`.simulate`: :func:`simulate` (one plant, Python floats) and :func:`simulate_batch`
  (N plants on NumPy arrays) through the same :func:`run_loop`;
- :mod:`.result_bag`: an offline result as a rosbag2/MCAP bag with the node graph's topics.
"""

from .result_bag import DIVERGENCE_KEY, SOURCE, divergence_from_custom_data, result_rows, write_result_bag
from .simulate import DIVERGENCE_LIMIT, BatchParams, SimResult, draw_parameters, run_loop, simulate, simulate_batch

__all__ = [
    'DIVERGENCE_KEY', 'DIVERGENCE_LIMIT', 'SOURCE', 'BatchParams', 'SimResult', 'divergence_from_custom_data',
    'draw_parameters', 'result_rows', 'run_loop', 'simulate', 'simulate_batch', 'write_result_bag',
]
