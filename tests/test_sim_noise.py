"""The counter-based noise: a pure function of (seed, step, stream), well distributed, and the
streams of different uses never overlap."""

import numpy as np

from sim import noise
from sim.noise import normal_pair, uniform


def test_each_noise_source_draws_numbers_no_other_source_draws():
    """A shared stream would hand two sources the same numbers (the yaw noise once read the
    UAV's x noise): collect what each source draws at each step and look for repeats."""
    sources = {
        "pose": (noise.STREAM_POSE, 2),
        "target": (noise.STREAM_TARGET, 2),
        "yaw": (noise.STREAM_YAW, 1),
        "floor": (noise.STREAM_FLOOR, 2 * 100),  # two wheels, up to 100 substeps
    }
    for seed in (0, 7):
        for step in (0, 1, 999):
            seen: dict[float, str] = {}
            for name, (first, count) in sources.items():
                for stream in range(first, first + count):
                    assert stream < noise.N_STREAMS
                    v = uniform(seed, step, stream)
                    assert v not in seen, f"{name} draws what {seen.get(v)} draws"
                    seen[v] = name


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
