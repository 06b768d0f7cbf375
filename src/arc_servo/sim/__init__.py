"""Simulation without ROS: one plant or a batch, and a result written as a bag.

- :mod:`.simulate`: :func:`simulate` (one plant, Python floats) and :func:`simulate_batch`
  (N plants on NumPy arrays) through the same :func:`run_loop`; :func:`stream_batch` (the
  batch's loop, each sample handed to a reduction instead of recorded) with the plants of a
  study drawn by :func:`draw_plants` (plant i from :func:`plant_stream`) after
  :func:`check_batch`;
- :mod:`.result_bag`: an offline result as a rosbag2/MCAP bag with the node graph's topics.
"""

from .result_bag import DIVERGENCE_KEY, SOURCE, divergence_from_custom_data, result_rows, write_result_bag
from .simulate import (
    DIVERGENCE_LIMIT,
    BatchObserver,
    BatchParams,
    SimResult,
    available_memory,
    check_batch,
    draw_parameters,
    draw_plants,
    plant_stream,
    run_loop,
    simulate,
    simulate_batch,
    stream_batch,
)

__all__ = [
    'DIVERGENCE_KEY', 'DIVERGENCE_LIMIT', 'SOURCE', 'BatchObserver', 'BatchParams', 'SimResult', 'available_memory',
    'check_batch', 'divergence_from_custom_data', 'draw_parameters', 'draw_plants', 'plant_stream', 'result_rows',
    'run_loop', 'simulate', 'simulate_batch', 'stream_batch', 'write_result_bag',
]
