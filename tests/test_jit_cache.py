"""Compiled kernels are rebuilt when any source they inline changes."""

from pathlib import Path

from sim._jit_cache import STAMP, drop_stale_cache


def make_tree(tmp_path: Path) -> Path:
    for d in ("sim", "sim/__pycache__"):
        (tmp_path / d).mkdir()
    (tmp_path / "sim" / "kernel.py").write_text("x = 1\n")
    (tmp_path / "sim" / "expert.py").write_text("y = 1\n")
    return tmp_path


def test_a_change_in_an_inlined_source_drops_the_compiled_files(tmp_path, monkeypatch):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    root = make_tree(tmp_path)
    cache = root / "sim" / "__pycache__"
    (cache / "kernel.f-1.py311.nbi").write_text("old")
    assert drop_stale_cache(root)  # no stamp yet: built from unknown sources
    assert not list(cache.glob("*.nbi")) and (cache / STAMP).exists()
    (cache / "kernel.f-1.py311.nbi").write_text("fresh")
    assert not drop_stale_cache(root)  # same sources: kept
    assert (cache / "kernel.f-1.py311.nbi").exists()
    (root / "sim" / "expert.py").write_text("y = 2\n")  # another file than the kernel's
    assert drop_stale_cache(root)
    assert not (cache / "kernel.f-1.py311.nbi").exists()


def test_a_cache_kept_elsewhere_is_left_alone(tmp_path, monkeypatch):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "elsewhere"))
    root = make_tree(tmp_path)
    (root / "sim" / "__pycache__" / "k.nbi").write_text("x")
    assert not drop_stale_cache(root)
    assert (root / "sim" / "__pycache__" / "k.nbi").exists()
