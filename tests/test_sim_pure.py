"""sim/ is the pure core: importing every module of it loads no knowledge-base, validation,
web, storage or viewer package (the arrow points from kb and app to sim, never back)."""

import json
import subprocess
import sys

FORBIDDEN = ("kb", "app", "pydantic", "pydantic_core", "fastapi", "starlette", "uvicorn",
             "sqlalchemy", "alembic", "psycopg", "viser", "httpx")  # fmt: skip


def test_importing_all_of_sim_loads_nothing_but_numpy_numba_and_the_standard_library():
    code = (
        "import importlib, json, pkgutil, sys, sim\n"
        "names = [m.name for m in pkgutil.iter_modules(sim.__path__, 'sim.')]\n"
        "for n in names: importlib.import_module(n)\n"
        "print(json.dumps({'modules': names, 'loaded': sorted(sys.modules)}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=300)  # fmt: skip
    got = json.loads(out.stdout)
    assert {"sim.engine", "sim.kernel", "sim.expert", "sim.metrics"} <= set(got["modules"])
    leaked = sorted(m for m in got["loaded"] if m.split(".")[0] in FORBIDDEN)
    assert leaked == []
