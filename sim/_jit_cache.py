"""Numba's on-disk cache, made safe to develop against.

numba invalidates a cached function when its own source file changes, but not when a function
it inlines from another file does (documented numba behaviour): the kernel inlines the PID, the
vehicle, the targets, the noise, the metrics and the expert controller, so an edit to any of those
would otherwise run stale machine code. Before the kernel is imported, the compiled files of
sim/ are dropped whenever the sources they were built from changed.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

STAMP = "numba-sources.sha256"


def kernel_sources(root: Path) -> list[Path]:
    """Every file whose compiled code can end up inlined in sim's kernels."""
    return sorted((root / "sim").glob("*.py"))


def drop_stale_cache(root: Path) -> bool:
    """Delete sim/__pycache__/*.nbi|*.nbc if the sources changed since they were built.
    Returns whether anything was dropped. Never raises: an unwritable tree is left as is."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return False  # a cache kept elsewhere is the user's to manage
    digest = hashlib.sha256()
    for path in kernel_sources(root):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    cache = root / "sim" / "__pycache__"
    stamp = cache / STAMP
    try:
        if stamp.read_text() == digest.hexdigest():
            return False
    except OSError:
        pass
    try:
        dropped = False
        for f in list(cache.glob("*.nbi")) + list(cache.glob("*.nbc")):
            f.unlink()
            dropped = True
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest.hexdigest())
        return dropped
    except OSError:
        return False
