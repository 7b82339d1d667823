"""What every test's app shares.

Starlette's TestClient sends `Host: testserver`, which the Host check (app.middleware.HostCheck)
refuses by default on a server bound to loopback: the apps the tests build in this process
serve that name too. Servers started as processes (tests/library_support.ServerProcess) get
no EXPERTPID_* variable from here and run with the real defaults; the tests of the Host rule
itself pass `allowed_hosts` explicitly."""

from __future__ import annotations

import os

TEST_HOSTS = "testserver,localhost,127.0.0.1,[::1]"
os.environ.setdefault("EXPERTPID_ALLOWED_HOSTS", TEST_HOSTS)
