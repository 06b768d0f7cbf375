"""Sensor model: noise and quantization, seeded, the same in the simulator and the graph."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arc_servo.errors import ModelError, ScenarioError
from arc_servo.model.sensor import Sensor, SensorConfig, parse_sensor
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import draw_parameters, simulate, simulate_batch

ENCODER = 2 * math.pi / 4096


def test_ideal_by_default() -> None:
    sc = load_scenario('paper')
    assert sc.sensor.ideal and sc.to_dict()['sensor'] == {'noise_std': [0.0, 0.0],
                                                        'quantization': [0.0, 0.0], 'seed': 0}
    assert Sensor(sc.sensor)((0.1, 1.0)) == (0.1, 1.0)


def test_noise_statistics_and_seed() -> None:
    cfg = SensorConfig((0.01, 0.0), (0.0, 0.0), seed=7)
    a, b = Sensor(cfg), Sensor(cfg)
    ya = np.array([a((1.0, 2.0)) for _ in range(20000)])
    yb = np.array([b((1.0, 2.0)) for _ in range(20000)])
    assert np.array_equal(ya, yb)                                 # reproducible from the seed
    assert ya[:, 0].std() == pytest.approx(0.01, rel=0.03)
    assert ya[:, 0].mean() == pytest.approx(1.0, abs=3e-4)
    assert np.all(ya[:, 1] == 2.0)
    other = np.array([Sensor(SensorConfig((0.01, 0.0), (0.0, 0.0), seed=8))((1.0, 2.0)) for _ in range(10)])
    assert not np.array_equal(other, ya[:10])


def test_quantization() -> None:
    s = Sensor(SensorConfig((0.0, 0.0), (ENCODER, 0.0)))
    for x in np.linspace(-3, 3, 101):
        y = s((float(x), 0.5))
        assert abs(y[0] - x) <= ENCODER / 2 + 1e-15
        assert y[0] / ENCODER == pytest.approx(round(y[0] / ENCODER), abs=1e-9)
        assert y[1] == 0.5


@pytest.mark.parametrize(('sec', 'field'), [
    ({'noise_std': [0.1]}, 'sensor.noise_std'),
    ({'noise_std': [0.1, -1.0]}, 'sensor.noise_std[1]'),
    ({'quantization': [0.0, 'x']}, 'sensor.quantization[1]'),
    ({'seed': -1}, 'sensor.seed'),
    ({'gain': 1.0}, 'sensor.gain'),
])
def test_bad_sensor_section(sec: dict, field: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_sensor(sec, 2)
    assert err.value.field == field


def test_simulate_measures_with_noise() -> None:
    sc = load_scenario('paper').with_overrides(
        sensor={'noise_std': [1e-4, 1e-2], 'quantization': [ENCODER, 0.0], 'seed': 3})
    r = simulate(sc, 4.0)
    x_true = r.extra['x_true']
    dev = r.x - x_true
    assert np.abs(dev[:, 0]).max() < ENCODER / 2 + 5e-4            # quantized, small noise
    assert dev[:, 1].std() == pytest.approx(1e-2, rel=0.1)
    e_true = np.abs(x_true[2000:, 0] - r.xd[2000:, 0])
    assert e_true.max() < 2e-3                                      # still tracks
    ideal = simulate(load_scenario('paper'), 4.0)
    chatter = np.sqrt(np.mean(np.diff(r.u[2000:]) ** 2))
    assert chatter > 10 * np.sqrt(np.mean(np.diff(ideal.u[2000:]) ** 2))   # noise shows in u


def test_batch_refuses_a_sensor() -> None:
    sc = load_scenario('paper').with_overrides(sensor={'noise_std': [1e-4, 0.0]})
    with pytest.raises(ModelError, match='sensor'):
        simulate_batch(sc, draw_parameters(sc, 2, np.random.default_rng(0)), 0.01)
