"""README.md stays a newcomer's page that works: short, its links and anchors (and those of
docs/*.md) resolve, its two commands are Makefile targets, and every script and subcommand it
names exists."""

from __future__ import annotations

import argparse
import os
import re
from pathlib import Path

import pytest
from docs_support import DOCS, README, ROOT

from app.cli import build_parser

MAX_README_LINES = 260
PAGES = [README, *sorted(DOCS.glob("*.md"))]

FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.S | re.M)
INLINE_CODE = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def _prose(text: str) -> str:
    """The text without fenced code blocks (their lines kept, blank)."""
    return FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but '-' and '_' dropped, spaces
    to '-'."""
    s = heading.strip().lower()
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for line in _prose(path.read_text(encoding="utf-8")).splitlines():
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        base = slug(m.group(1))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(path: Path) -> list[str]:
    text = INLINE_CODE.sub("", _prose(path.read_text(encoding="utf-8")))
    return LINK.findall(text)


def test_readme_is_a_page_long():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines; at most {MAX_README_LINES}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_and_anchors_resolve(page):
    bad = []
    for target in links(page):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # https:, mailto:, ...
            continue
        file_part, _, anchor = target.partition("#")
        dest = (page.parent / file_part).resolve() if file_part else page
        if not dest.exists():
            bad.append(f"{target}: no file {dest.relative_to(ROOT)}")
            continue
        if anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            bad.append(f"{target}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    assert not bad, f"{page.relative_to(ROOT)}: " + "; ".join(bad)


def test_first_code_block_is_make_run_and_make_test():
    m = FENCE.search(README.read_text(encoding="utf-8"))
    assert m, "README.md has no code block"
    body = m.group(0).splitlines()[1:-1]
    commands = [line.split("#", 1)[0].strip() for line in body if line.strip()]
    assert commands == ["make run", "make test"]
    makefile = (ROOT / "Makefile").read_text(encoding="utf-8")
    for target in ("run", "test"):
        assert re.search(rf"^{target}\s*:", makefile, re.M), f"no `{target}` target in Makefile"


def test_scripts_named_exist_and_are_executable():
    names = set(re.findall(r"\bscripts/([\w.-]*\w)", README.read_text(encoding="utf-8")))
    assert names, "README.md names no script"
    for name in sorted(names):
        path = ROOT / "scripts" / name
        assert path.is_file(), f"README.md names scripts/{name}, which does not exist"
        assert os.access(path, os.X_OK), f"scripts/{name} is not executable"


def test_subcommands_named_exist():
    actions = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    known = set(actions[0].choices)
    named = set(re.findall(r"\bexpertpid\s+([a-z][\w-]*)", README.read_text(encoding="utf-8")))
    assert named, "README.md names no subcommand"
    assert named <= known, f"not subcommands of expertpid: {sorted(named - known)}"
