"""Where the project's documentation lives, for the tests and scripts that read it.

README.md is the newcomer's page; the reference is in docs/*.md. The measured blocks
(``<!-- compare:rear -->`` and ``<!-- sweep:rear -->``), which tests/test_paper.py checks and
scripts/update-readme-figures rewrites, are in docs/paper.md.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = ROOT / "docs"
FIGURES = DOCS / "paper.md"
"""The page holding the measured blocks."""
STUDY = DOCS / "study.md"
"""The page holding the study's tables: `<!-- study: expertpid study ARGS -->` blocks."""


def block_pattern(name: str) -> re.Pattern[str]:
    """The measured block `name`: group 1 its opening, group 2 its text, group 3 its closing."""
    return re.compile(rf"(<!-- {name} -->\n```\n)(.*?)(\n```\n<!-- /{name} -->)", re.S)


def study_blocks() -> re.Pattern[str]:
    """A study block of docs/study.md: group 1 its opening, group 2 the command
    (`expertpid study ...`), group 3 its text (the command's output), group 4 its closing."""
    return re.compile(r"(<!-- study: (expertpid study [^>]*?) -->\n)(.*?)(\n<!-- /study -->)", re.S)
