"""The search's kernel calls share one compiled kernel: numba compiles a function once per
argument type and a read-only array is a type of its own, so the reference's evaluation (a
RuleTable's gains, read-only) once compiled the whole kernel a second time inside the first
search of `tune` (466 s for the PID's 378 evaluations at load 12, against 24 s for the
table's 855)."""

import dataclasses

import numpy as np
from numba import types

import kb
from sim.engine import GainEvaluator
from sim.kernel import advance_parallel, advance_serial
from sim.scenarios import RunSpec, build_case
from sim.target import resolve

TABLE = kb.default_document().to_table()


def _read_only_arrays(signature: tuple) -> list[types.Array]:
    out = []
    for t in signature:
        if isinstance(t, types.BaseTuple):
            out += _read_only_arrays(tuple(t.types))
        elif isinstance(t, types.Array) and not t.mutable:
            out.append(t)
    return out


def test_a_read_only_gain_array_runs_the_kernel_compiled_for_writable_ones():
    assert not TABLE.gains.flags.writeable  # what the reference's evaluation passes
    run = dataclasses.replace(RunSpec(), duration_s=0.2, scenario="rear")
    cases = [build_case(run, TABLE, resolve("rear", 0))]
    evaluate = GainEvaluator(cases, parallel=False)
    from_table = evaluate(TABLE.gains[None])
    writable = evaluate(np.array(TABLE.gains[None]))
    np.testing.assert_array_equal(from_table, writable)
    assert advance_serial.signatures  # it ran, compiled or loaded from the cache
    for kernel in (advance_serial, advance_parallel):
        for sig in kernel.signatures:
            assert not _read_only_arrays(sig), f"{kernel.__name__} compiled for {sig}"
