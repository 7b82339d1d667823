"""Compiled kernels are cached under a directory keyed by every source of sim/, wherever the
cache is kept: an edit to a function the kernel inlines from another file runs the edited
code, with NUMBA_CACHE_DIR set or not."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from sim import _jit_cache as J
from sim import controllers as C
from sim import target
from sim.engine import Case, simulate

ROOT = Path(__file__).resolve().parent.parent


def make_tree(tmp_path: Path) -> Path:
    (tmp_path / "sim").mkdir(parents=True)
    (tmp_path / "sim" / "kernel.py").write_text("x = 1\n")
    (tmp_path / "sim" / "pid.py").write_text("y = 1\n")
    return tmp_path


def test_the_cache_directory_follows_every_source_and_comes_back_with_them(tmp_path, monkeypatch):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    root = make_tree(tmp_path)
    first = J.keyed_cache_dir(root)
    assert first is not None and first.parent == root / "sim" / "__pycache__"
    assert J.keyed_cache_dir(root) == first  # same sources: same place
    (root / "sim" / "pid.py").write_text("y = 2\n")  # another file than the kernel's
    edited = J.keyed_cache_dir(root)
    assert edited is not None and edited != first
    (root / "sim" / "pid.py").write_text("y = 1\n")
    assert J.keyed_cache_dir(root) == first


def test_with_numba_cache_dir_set_the_keyed_directory_is_inside_it(tmp_path, monkeypatch):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "elsewhere"))
    root = make_tree(tmp_path / "tree")
    path = J.keyed_cache_dir(root)
    assert path is not None and path.parent == tmp_path / "elsewhere"
    assert path.name == J.PREFIX + J.sources_digest(root)[:20]
    (root / "sim" / "pid.py").write_text("y = 2\n")
    assert J.keyed_cache_dir(root) != path


def test_a_read_only_tree_caches_in_the_users_directory(tmp_path, monkeypatch):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "home-cache"))
    root = make_tree(tmp_path / "tree")
    (root / "sim" / "__pycache__").write_text("not a directory")  # nothing can go in there
    path = J.keyed_cache_dir(root)
    assert path is not None and path.parent == tmp_path / "home-cache" / "expertpid-numba"


def test_old_keyed_directories_are_pruned_keeping_the_most_recent(tmp_path, monkeypatch):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "shared"))
    root = make_tree(tmp_path / "tree")
    seen = []
    for k in range(J.KEEP_SHARED + 2):
        (root / "sim" / "pid.py").write_text(f"y = {k}\n")
        path = J.keyed_cache_dir(root)
        assert path is not None
        os.utime(path, (1000.0 + k, 1000.0 + k))  # one after the other, as time goes on
        seen.append(path)
    left = sorted((tmp_path / "shared").iterdir())
    assert left == sorted(seen[-J.KEEP_SHARED :])
    # in the tree: the current sources' and the previous ones', and no flat files of before
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    cache = root / "sim" / "__pycache__"
    cache.mkdir()
    (cache / "kernel.advance_serial-1.py311.nbi").write_text("old")
    (cache / "kernel.cpython-311.pyc").write_text("bytecode")
    for k in range(3):
        (root / "sim" / "pid.py").write_text(f"y = {k}\n")
        path = J.keyed_cache_dir(root)
        assert path is not None
        os.utime(path, (1000.0 + k, 1000.0 + k))
    assert len(list(cache.glob(J.PREFIX + "*"))) == J.KEEP_IN_TREE
    assert sorted(p.name for p in cache.iterdir() if not p.is_dir()) == ["kernel.cpython-311.pyc"]


def test_the_keyed_directory_is_numbas_only_while_sim_compiles(tmp_path, monkeypatch):
    from numba.core import config

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "c"))
    before = config.CACHE_DIR
    with J.sources_keyed_cache(make_tree(tmp_path / "tree")) as path:
        assert str(path) == config.CACHE_DIR
    assert before == config.CACHE_DIR


def test_every_module_of_sim_that_compiles_is_imported_under_the_keyed_cache():
    compiling = {p.stem for p in (ROOT / "sim").glob("*.py") if "njit" in p.read_text()}
    assert compiling == set(J.COMPILED)
    from sim.kernel import advance_serial

    assert Path(advance_serial.stats.cache_path).parent.name.startswith(J.PREFIX)


RUN = """
import json, sim
from sim import controllers as C, target
from sim.engine import Case, simulate
from sim.kernel import advance_serial
r = simulate(Case(target.rear(), C.traditional_pid(), duration_s=2.0))
st = advance_serial.stats
print(json.dumps({"sim": sim.__file__, "x": float(r.trace.columns["x"][-1]),
                  "cache": st.cache_path, "hits": sum(st.cache_hits.values()),
                  "misses": sum(st.cache_misses.values())}))
"""


@pytest.mark.slow
def test_an_edit_to_an_inlined_function_runs_with_numba_cache_dir_set(tmp_path):
    """A copy of sim/, one NUMBA_CACHE_DIR for every run. The kernel's dispatcher says whether
    it compiled (a cache miss) or loaded its machine code (a hit), and from which directory."""
    tree = tmp_path / "tree"
    shutil.copytree(ROOT / "sim", tree / "sim", ignore=shutil.ignore_patterns("__pycache__"))
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"), PYTHONPATH=str(tree))

    def run() -> dict:
        out = subprocess.run([sys.executable, "-c", RUN], cwd=tree, env=env, check=True,
                             capture_output=True, text=True, timeout=600)  # fmt: skip
        got = json.loads(out.stdout.strip().splitlines()[-1])
        assert Path(got["sim"]).parent == tree / "sim"  # the copy, not the checkout
        assert Path(got["cache"]).is_relative_to(tmp_path / "cache")
        return got

    first = run()
    assert first["misses"] >= 1 and first["hits"] == 0  # compiled, into the cache
    again = run()
    assert again["hits"] >= 1 and again["misses"] == 0  # the same sources: loaded from it
    assert again["x"] == first["x"] and again["cache"] == first["cache"]

    pid = tree / "sim" / "pid.py"
    source = pid.read_text()
    line = "    p = gains.kp * e\n"
    assert line in source, "the test edits this line of sim/pid.py's pid_step: update it"
    pid.write_text(source.replace(line, "    p = 2.0 * gains.kp * e\n"))
    edited = run()
    assert edited["misses"] >= 1 and edited["hits"] == 0  # compiled again
    assert edited["cache"] != first["cache"]
    # and it is the edited code that ran: the same as doubling both kp in this checkout
    g = C.TRADITIONAL_GAINS
    doubled = (2 * g[0], g[1], g[2], 2 * g[3], g[4], g[5])
    expected = simulate(Case(target.rear(), C.traditional_pid(doubled), duration_s=2.0))
    assert edited["x"] == float(expected.trace.columns["x"][-1]) != first["x"]

    pid.write_text(source)  # undone: the first build is still there
    back = run()
    assert back["hits"] >= 1 and back["misses"] == 0
    assert back["x"] == first["x"] and back["cache"] == first["cache"]
