"""Numba's on-disk cache, keyed by every source of sim/, wherever it is kept.

numba keys a cached function by its own source file only, not by the functions it inlines from
other files (documented numba behaviour): the kernel inlines the PID, the vehicle, the targets,
the noise, the metrics and the expert controller, so an edit to any of those would otherwise run
stale machine code. So sim's compiled functions are cached in a directory named after a digest
of all of sim/*.py, `<base>/expertpid-<digest>/`: an edit makes another digest, hence another
directory, and old machine code is never found. base is NUMBA_CACHE_DIR when it is set (the
user's or the image's cache), else sim/__pycache__, else a user cache directory if the tree is
read-only.

numba fixes a function's cache directory when the function is decorated, from
`numba.config.CACHE_DIR`: `sources_keyed_cache` points it at the keyed directory while
sim/__init__ imports the modules that compile (`COMPILED`) and restores it after, so numba
functions of other packages are not touched. Directories of other digests are pruned: in the
tree all but the previous one (a process still running the sources before an edit keeps its
own), in a shared base all but the KEEP_SHARED most recently used (several checkouts may share
one NUMBA_CACHE_DIR).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

PREFIX = "expertpid-"
KEEP_IN_TREE = 2
KEEP_SHARED = 4
COMPILED = (
    "fastmath",
    "noise",
    "pid",
    "vehicle",
    "target",
    "expert",
    "metrics",
    "pursuit",
    "schedule",
    "fuzzy",
    "kernel",
)
"""The modules of sim/ with compiled (numba) functions, imported under the keyed cache."""


def kernel_sources(root: Path) -> list[Path]:
    """Every file whose compiled code can end up inlined in sim's kernels."""
    return sorted((root / "sim").glob("*.py"))


def sources_digest(root: Path) -> str:
    """sha256 over the names and contents of sim/*.py under root."""
    digest = hashlib.sha256()
    for path in kernel_sources(root):
        digest.update(path.name.encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


def _user_cache() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "expertpid-numba"


def keyed_cache_dir(root: Path) -> Path | None:
    """The directory, created, where sim's compiled code is cached for the sources under root;
    None if no candidate is writable (numba then finds its own place, or compiles in memory).
    Never raises."""
    try:
        name = PREFIX + sources_digest(root)[:20]
    except OSError:
        return None
    user = os.environ.get("NUMBA_CACHE_DIR")
    bases = [(Path(user), KEEP_SHARED)] if user else []
    bases += [(root / "sim" / "__pycache__", KEEP_IN_TREE), (_user_cache(), KEEP_SHARED)]
    for base, keep in bases:
        path = base / name
        try:
            path.mkdir(parents=True, exist_ok=True)
            tempfile.TemporaryFile(dir=path).close()
            os.utime(path)  # most recently used
        except OSError:
            continue
        _prune(base, path, keep, in_tree=base == root / "sim" / "__pycache__")
        return path
    return None


def _prune(base: Path, current: Path, keep: int, in_tree: bool) -> None:
    """Remove the keyed directories under base beyond the `keep` most recently used (current
    counts as one); in the tree also the flat cache files numba wrote there before."""
    try:
        others = [p for p in base.glob(PREFIX + "*") if p.is_dir() and p != current]
        others.sort(key=lambda p: p.stat().st_mtime, reverse=True)
        for old in others[keep - 1 :]:
            shutil.rmtree(old, ignore_errors=True)
        if in_tree:
            for flat in [*base.glob("*.nbi"), *base.glob("*.nbc"), base / "numba-sources.sha256"]:
                flat.unlink(missing_ok=True)
    except OSError:
        pass


@contextlib.contextmanager
def sources_keyed_cache(root: Path) -> Iterator[Path | None]:
    """While inside, functions decorated with numba's cache=True are cached in
    keyed_cache_dir(root) (numba.config.CACHE_DIR points there); restored on the way out."""
    from numba.core import config as numba_config

    config: Any = numba_config  # (CACHE_DIR is set on the module at run time)
    path = keyed_cache_dir(root)
    before = config.CACHE_DIR
    if path is not None:
        config.CACHE_DIR = str(path)
    try:
        yield path
    finally:
        config.CACHE_DIR = before
