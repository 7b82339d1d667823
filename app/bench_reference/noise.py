"""Counter-based random numbers: a pure function of (seed, step, stream).

The noise a robot sees depends only on its own seed and the step index, never on how many
robots share a batch, how steps are chunked, or which thread steps it: so a batch of one equals
the single simulation bit for bit, and every run is reproducible.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_STREAMS = np.uint64(256)
_INV53 = 1.0 / 9007199254740992.0

STREAM_POSE = 0  # streams 0, 1: the UGV's measured x, y
STREAM_TARGET = 2  # streams 2, 3: the UAV's measured x, y
STREAM_YAW = 4  # streams 4, 5: the UGV's measured yaw (one of the pair is used)
STREAM_FLOOR = 6  # + 2 * substep: the two wheels, per physics substep (substeps <= 100)
N_STREAMS = 256  # streams per step; every stream above stays below it


@njit(cache=True, inline="always")
def _mix(z: np.uint64) -> np.uint64:
    """splitmix64's finaliser."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit(cache=True, inline="always")
def uniform(seed: int, step: int, stream: int) -> float:
    """A uniform number in (0, 1) for (seed, step, stream); stream < N_STREAMS."""
    key = _mix(np.uint64(seed) * _GOLDEN + np.uint64(1))
    z = _mix(key + (np.uint64(step) * _STREAMS + np.uint64(stream)) * _GOLDEN)
    return (float(z >> _S11) + 0.5) * _INV53


@njit(cache=True, inline="always")
def normal_pair(seed: int, step: int, stream: int) -> tuple[float, float]:
    """Two independent standard normals (Box-Muller) from streams `stream` and `stream + 1`."""
    u1 = uniform(seed, step, stream)
    u2 = uniform(seed, step, stream + 1)
    r = math.sqrt(-2.0 * math.log(u1))
    a = 2.0 * math.pi * u2
    return r * math.cos(a), r * math.sin(a)
