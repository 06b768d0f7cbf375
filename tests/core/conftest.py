"""Shared fixtures of the ROS-free tests (tests/core)."""

import copy

import pytest


def _third_order_dict():
    """Order-3 plant, p = 1 (Y_1 = sin x1), defined only through a scenario mapping."""
    return {
        'name': 'third_order',
        'plant': {'order': 3, 'regressors': ['sin(x1)'], 'disturbance': '0.02 * cos(t) * x2',
                  'a': [-1.0], 'b': 1.0, 'backlash': {'m': 1.1, 'B_r': 0.2, 'B_l': -0.3},
                  'x0': [0.05, 0.0, 0.0], 'u0': 0.0, 'w0': 0.0, 'substeps': 2},
        'bounds': {'a_min': [-2.0], 'a_max': [0.0], 'b_min': 0.8, 'b_max': 1.2,
                   'm_min': 0.9, 'm_max': 1.3, 'mBr_min': 0.1, 'mBr_max': 0.4,
                   'mBl_min': -0.5, 'mBl_max': -0.2, 'B0': 0.05, 'delta_d': 0.5, 'delta_Delta': 0.5},
        'controller': {'period': 0.001, 'lambda': 3.0, 'k_s1': 5.0, 'epsilon': 0.01,
                       'gamma': [5.0, 5.0, 5.0],
                       'theta0': {'m_hat': 1.1, 'b_hat': 1.0, 'a_hat': [-1.0], 'd_c_hat': 0.0}},
        'trajectory': {'type': 'sines', 'amplitudes': [0.3, 0.2], 'frequencies': [0.7, 1.3]},
        'run': {'duration': 8.0, 'transient': 4.0},
    }


@pytest.fixture
def third_order_dict():
    return copy.deepcopy(_third_order_dict())
