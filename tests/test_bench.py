"""The benchmark's numpy reference is the same model as the kernel, so that the speed-up
compares two programs of one model (the figures' arithmetic: tests/test_cli.py)."""

import numpy as np

import kb
from app import numpy_reference
from sim import controllers as C
from sim import target
from sim.engine import Batch, Case

TABLE = kb.default_document().to_table()


def test_the_numpy_reference_follows_the_kernels_trajectories():
    cases = [Case(target.random_motion(i), C.expert_smooth(TABLE), seed=i, duration_s=8.0)
             for i in range(24)]  # fmt: skip
    ref = numpy_reference.run(cases, 400)
    batch = Batch(cases)
    got = batch.run()
    assert np.allclose(ref["x"], batch.state[:, 0], rtol=0, atol=1e-9)
    assert np.allclose(ref["y"], batch.state[:, 1], rtol=0, atol=1e-9)
    assert np.allclose(ref["average_deviation_m"], [m.average_deviation_m for m in got],
                       rtol=1e-9)  # fmt: skip
    assert np.array_equal(ref["rule_switches"], [m.rule_switches for m in got])
    assert np.allclose(ref["max_jump_angular"], [m.max_control_jump["angular"] for m in got],
                       rtol=1e-7)  # fmt: skip
