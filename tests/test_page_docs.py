"""The page's small routes: docs/*.md as HTML pages with an anchor on every heading (so the
metric links of Compare land on their definitions), raw Markdown beside them, nothing outside
docs/ reachable; GET /api/whoami, which answers 200 for everyone with the role; and the
pictures README and the docs show are those scripts/screenshots takes, at its sizes."""

from __future__ import annotations

import re
import struct
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from docs_support import DOCS, README, ROOT
from fastapi.testclient import TestClient
from test_readme import anchors

from app.labels import METRIC_ROWS
from app.main import create_app
from app.page import render_doc
from app.settings import Settings

sys.path.insert(0, str(ROOT / "scripts"))
import screenshots  # scripts/screenshots.py: which pictures it takes

TOKEN = "s3cret-token"


def make_client(tmp_path: Path, **settings: Any) -> TestClient:
    return TestClient(create_app(Settings(db_url=f"sqlite:///{tmp_path / 'lab.db'}", **settings)))


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    with make_client(tmp_path_factory.mktemp("docs")) as c:
        yield c


def html_ids(text: str) -> set[str]:
    return set(re.findall(r'<h[1-6][^>]* id="([^"]+)"', text))


@pytest.mark.parametrize("path", sorted(DOCS.glob("*.md")), ids=lambda p: p.stem)
def test_every_docs_page_is_html_with_githubs_anchors_on_its_headings(
    client: TestClient, path: Path
) -> None:
    r = client.get(f"/doc/{path.stem}")
    assert r.status_code == 200
    assert r.headers["content-type"] == "text/html; charset=utf-8"
    # The anchors GitHub makes (tests/test_readme.py computes them from the Markdown).
    assert html_ids(r.text) == anchors(path)
    # A link to a sibling page goes to its HTML page, anchor kept; raw stays one click away.
    assert not re.search(r'href="(?!' + path.stem + r'\.md")[a-z_-]+\.md', r.text)
    raw = client.get(f"/doc/{path.stem}.md")
    assert raw.headers["content-type"] == "text/plain; charset=utf-8"
    assert raw.text == path.read_text(encoding="utf-8")


def test_each_metric_of_compare_links_to_a_heading_of_its_own(client: TestClient) -> None:
    for row in METRIC_ROWS:
        page, _, anchor = row.doc.partition("#")
        r = client.get(f"/doc/{page}")
        assert r.status_code == 200
        heading = re.search(rf'<h3 id="{re.escape(anchor)}"[^>]*>(.*?)</h3>', r.text)
        assert heading, f"{row.key}: no heading #{anchor} in /doc/{page}"
        assert f"<code>{anchor}</code>" in heading.group(1)


@pytest.mark.parametrize(
    "path",
    ["/doc/..%2Fpyproject", "/doc/../README", "/doc/README", "/doc/%2e%2e%2fREADME.md",
     "/doc/img/..%2F..%2Fpyproject.toml", "/doc/img/nope.png", "/doc/Metrics"],
)  # fmt: skip
def test_nothing_outside_docs_is_served(client: TestClient, path: str) -> None:
    r = client.get(path)
    assert r.status_code == 404, path
    assert "[project]" not in r.text and "# expertpid-lab" not in r.text


def test_the_pictures_of_the_docs_are_served(client: TestClient) -> None:
    r = client.get("/doc/img/page.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content == (DOCS / "img" / "page.png").read_bytes()


def test_whoami_is_200_for_everyone_with_the_role(tmp_path: Path) -> None:
    with make_client(tmp_path, instructor_token=TOKEN) as c:
        cases = {
            None: ("student", "none"),
            "Bearer wrong": ("student", "refused"),
            f"Bearer {TOKEN}": ("instructor", "accepted"),
            f"Basic {TOKEN}": ("student", "none"),
        }
        for header, (role, token) in cases.items():
            r = c.get("/api/whoami", headers={"Authorization": header} if header else {})
            assert r.status_code == 200
            assert r.json() == {"role": role, "open": False, "token": token}, header
    with make_client(tmp_path, instructor_token=None) as c:
        assert c.get("/api/whoami").json() == {"role": "instructor", "open": True, "token": "none"}


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path.name} is not a PNG"
    return struct.unpack(">II", head[16:24])


def test_the_pictures_readme_and_the_docs_show_are_those_scripts_screenshots_takes() -> None:
    shown = {
        Path(m).name
        for page in (README, *DOCS.glob("*.md"))
        for m in re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", page.read_text(encoding="utf-8"))
    }
    assert shown, "no pictures"
    assert shown <= set(screenshots.PICTURES), shown - set(screenshots.PICTURES)
    assert {"page.png", "page-1024.png"} <= {
        Path(m).name for m in re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", README.read_text())
    }
    for name in screenshots.PICTURES:
        assert (DOCS / "img" / name).is_file(), name
    # The whole window at the sizes the script names: the pictures are its, not older ones.
    for name, size in screenshots.WINDOWS.items():
        assert _png_size(DOCS / "img" / name) == size, name


def test_a_tables_alignment_is_a_class_not_an_inline_style() -> None:
    html = render_doc("x", "| n | value |\n|:--|--:|\n| a | 1 |\n")
    assert "style=" not in html.split("</head>")[1]
    assert '<td class="align-right">1</td>' in html and '<th class="align-left">n</th>' in html
    assert '<link rel="stylesheet" href="../static/docs.css">' in html
