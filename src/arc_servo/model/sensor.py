"""The measurement: white noise and quantization on the state the controller sees.

The paper's case against backlash inverses rests on measurement noise (the inverse
chatters on it, ref. [8]), so a fair comparison needs a sensor model. Each state
component i is measured as

    y_i = q_i · round((x_i + σ_i ν_i) / q_i)      (ν_i ~ N(0, 1) white; q_i = 0: no rounding)

e.g. an encoder of 4096 counts per revolution on x1 has q_1 = 2π/4096. The noise comes
from a seeded generator, one draw of n values per sample, so the offline simulator and a
lockstep run of the node graph see the same noise sample for sample.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import ScenarioError
from ..limits import value_error

__all__ = ['SENSOR_KEYS', 'Sensor', 'SensorConfig', 'ideal_sensor', 'parse_sensor']

SENSOR_KEYS = {'noise_std', 'quantization', 'seed'}


@dataclass(frozen=True)
class SensorConfig:
    """Sensor model of one plant.

    Attributes:
        noise_std: σ_i of the white noise on each state component (≥ 0).
        quantization: q_i of each component (≥ 0; 0 = none).
        seed: Seed of the noise generator.
    """

    noise_std: tuple[float, ...]
    quantization: tuple[float, ...]
    seed: int = 0

    @property
    def ideal(self) -> bool:
        """True when the sensor returns the state unchanged."""
        return not any(self.noise_std) and not any(self.quantization)

    def to_dict(self) -> dict[str, Any]:
        """Normalised ``sensor`` section."""
        return {'noise_std': list(self.noise_std), 'quantization': list(self.quantization), 'seed': self.seed}


def ideal_sensor(n: int) -> SensorConfig:
    """No noise, no quantization."""
    return SensorConfig((0.0,) * n, (0.0,) * n, 0)


def parse_sensor(sec: Mapping[str, Any] | None, n: int) -> SensorConfig:
    """Parse the optional ``sensor`` section of a scenario.

    Args:
        sec: The section, or None (ideal sensor).
        n: Plant order.

    Returns:
        The sensor model.

    Raises:
        ScenarioError: Unknown keys, wrong lengths, negative values, a bad seed.
    """
    if sec is None:
        return ideal_sensor(n)
    if not isinstance(sec, Mapping):
        raise ScenarioError('sensor', f'expected a mapping, got {type(sec).__name__}')
    extra = set(sec) - SENSOR_KEYS
    if extra:
        raise ScenarioError(f'sensor.{sorted(extra)[0]}', f'unknown key (allowed: {", ".join(sorted(SENSOR_KEYS))})')
    out = {}
    for key in ('noise_std', 'quantization'):
        v = sec.get(key, [0.0] * n)
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise ScenarioError(f'sensor.{key}', f'expected a list of {n} numbers')
        for i, x in enumerate(v):
            err = value_error(f'sensor.{key}', x)
            if err is not None:
                raise ScenarioError(f'sensor.{key}[{i}]', err)
        out[key] = tuple(float(x) for x in v)
    seed = sec.get('seed', 0)
    err = value_error('sensor.seed', seed)
    if err is not None:
        raise ScenarioError('sensor.seed', err)
    return SensorConfig(out['noise_std'], out['quantization'], seed)


class Sensor:
    """Stateful measurement of one plant's state (see the module docstring).

    Args:
        config: The sensor model.
    """

    def __init__(self, config: SensorConfig) -> None:
        self.config = config
        self.sigma = config.noise_std
        self.q = config.quantization
        self.noisy = any(self.sigma)
        self.rng = np.random.default_rng(config.seed)

    def __call__(self, x: Sequence[float]) -> tuple[float, ...]:
        """The measurement of state x (one noise draw per call)."""
        if self.config.ideal:
            return tuple(x)
        nu = self.rng.standard_normal(len(x)).tolist() if self.noisy else [0.0] * len(x)
        out = []
        # strict=False: every step; the sizes are n by construction (parse_sensor, the plant's state)
        for xi, s, q, v in zip(x, self.sigma, self.q, nu, strict=False):
            y = xi + s * v
            out.append(q * round(y / q) if q > 0 else y)
        return tuple(out)
