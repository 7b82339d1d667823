"""Memory the server gives back when it is done with it.

glibc's malloc serves a block of at least its mmap threshold (128 KiB at first) with a
mapping of its own, returned to the system when freed; but each time such a block is freed,
the threshold rises to its size (up to 32 MiB), so that later blocks of that size come from
the heaps, whose free space stays in the process. A server that builds a run-log file of a
few megabytes for each download, a JSON frame of a few hundred kilobytes, a refused body,
keeps after a lesson what its busiest minute needed (measured: 20 threads each building and
dropping five 10 MB files left 53 MB more RSS; with the threshold held, none).

`return_large_blocks()` holds the threshold where glibc starts it (setting it disables the
rise, glibc's mallopt(3)). Called where the live side starts (the app's lifespan, so
`expertpid serve`) and in its child processes (the 3D views' host, the run-log builders); not
by the batch commands, whose large arrays would cost a mapping and its page faults each. Off
glibc it does nothing."""

from __future__ import annotations

import ctypes
import logging

M_MMAP_THRESHOLD = -3  # glibc's <malloc.h>
MMAP_THRESHOLD_BYTES = 128 * 1024
"""Blocks of at least this size get a mapping of their own (glibc's initial threshold)."""

log = logging.getLogger(__name__)


def return_large_blocks(threshold: int = MMAP_THRESHOLD_BYTES) -> bool:
    """Hold glibc's mmap threshold at `threshold` bytes, so that freed large blocks go back
    to the system. Returns whether it was set (False where malloc is not glibc's)."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    done = bool(mallopt(M_MMAP_THRESHOLD, threshold))
    if not done:
        log.info("malloc's mmap threshold could not be set: freed large blocks may stay")
    return done
