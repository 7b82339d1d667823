"""The pure simulation core: vehicle, targets, controllers, metrics and the batch engine."""

from pathlib import Path as _Path

from sim._jit_cache import drop_stale_cache as _drop_stale_cache

_drop_stale_cache(_Path(__file__).resolve().parent.parent)
