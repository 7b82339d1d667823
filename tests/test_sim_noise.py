"""The counter-based noise: a pure function of (seed, step, stream), well distributed, and the
streams of different uses never overlap."""

import numpy as np

from sim import noise
from sim.noise import normal_pair, uniform


def test_streams_of_different_uses_do_not_overlap():
    used = [
        {noise.STREAM_POSE, noise.STREAM_POSE + 1},
        {noise.STREAM_TARGET, noise.STREAM_TARGET + 1},
        {noise.STREAM_YAW, noise.STREAM_YAW + 1},
        {noise.STREAM_FLOOR + i for i in range(2 * 100)},
    ]
    everything = set().union(*used)
    assert len(everything) == sum(len(u) for u in used)
    assert max(everything) < noise.N_STREAMS


def test_same_inputs_same_number_and_neighbours_differ():
    assert uniform(7, 100, 3) == uniform(7, 100, 3)
    keys = [(seed, step, stream) for seed in range(4) for step in range(4) for stream in range(4)]
    values = [uniform(*key) for key in keys]
    assert len(set(values)) == len(keys)


def test_normals_are_standard_and_streams_uncorrelated():
    n = 20_000
    a = np.array([normal_pair(3, k, noise.STREAM_POSE) for k in range(n)])
    b = np.array([normal_pair(3, k, noise.STREAM_TARGET) for k in range(n)])
    for col in (a[:, 0], a[:, 1], b[:, 0]):
        assert abs(col.mean()) < 0.03 and abs(col.std() - 1.0) < 0.03
    assert abs(np.corrcoef(a[:, 0], b[:, 0])[0, 1]) < 0.03
    assert abs(np.corrcoef(a[:, 0], a[:, 1])[0, 1]) < 0.03
    u = np.array([uniform(5, k, 9) for k in range(n)])
    assert u.min() > 0.0 and u.max() < 1.0
