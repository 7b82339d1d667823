"""The pure simulation core: vehicle, targets, controllers, metrics and the batch engine."""

import importlib as _importlib
from pathlib import Path as _Path

from sim._jit_cache import COMPILED as _COMPILED
from sim._jit_cache import sources_keyed_cache as _sources_keyed_cache

# The compiled modules are imported here, so that numba caches their functions under a
# directory keyed by every source of sim/ (sim._jit_cache says why).
with _sources_keyed_cache(_Path(__file__).resolve().parent.parent):
    for _name in _COMPILED:
        _importlib.import_module(f"sim.{_name}")
