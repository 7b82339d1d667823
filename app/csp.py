"""The Content-Security-Policy of each kind of answer (app.middleware.SecurityHeaders).

- The page (static/, everything else): only this server's scripts, styles and images
  (`'self'`, no inline script), websockets to this host, framed only by itself.
- A session's 3D view (/viser/{id}/, viser's browser client): one HTML file whose inline
  loader unpacks (zstd in WebAssembly) and then injects the client's script and styles. Its
  scripts are allowed by their sha256 hashes, computed at start from the installed file
  (`viewer_script_hashes`), no other inline script; `'wasm-unsafe-eval'` for the
  decompressor, and `'unsafe-eval'` because the client's Gaussian-splat sorter (an
  Emscripten embind module) builds its bindings with `Function(...)` when it loads. Its
  styles, injected at run time by the client's UI library, need `'unsafe-inline'` (styles
  only).
- FastAPI's API docs (/docs, /redoc) load Swagger UI and ReDoc from their CDN with an
  inline script: that policy allows exactly those.
"""

from __future__ import annotations

import base64
import hashlib
import html
import logging
import re
from collections.abc import Callable, MutableMapping
from functools import cache
from pathlib import Path
from typing import Any

__all__ = ["policy_for", "viewer_script_hashes"]

log = logging.getLogger("uvicorn.error")

_HOST = re.compile(r"[A-Za-z0-9.\-]+(:\d{1,5})?|\[[0-9A-Fa-f:.]+\](:\d{1,5})?")
_COMMON = "base-uri 'self'; form-action 'self'; object-src 'none'; frame-ancestors 'self'"
DOCS_CDN = "https://cdn.jsdelivr.net"
"""Where FastAPI's /docs and /redoc pages take Swagger UI and ReDoc from."""


def _sha256(text: str) -> str:
    digest = hashlib.sha256(text.encode("utf-8")).digest()
    return f"'sha256-{base64.b64encode(digest).decode()}'"


_ALPHABET = (
    "!#$%()*+,-./0123456789:;=?@ABCDEFGHIJKLMNOPQRSTUVWXYZ[\\]^_abcdefghijklmnopqrstuvwxyz{|}~"
)
_INDEX = {c: i for i, c in enumerate(_ALPHABET)}


def _base88(text: str) -> bytes:
    """The loader's `de`: 5 characters -> 4 bytes (base 88), a short tail -> len - 1 bytes."""
    out = bytearray()
    full = len(text) - len(text) % 5
    for i in range(0, full, 5):
        v = 0
        for ch in text[i : i + 5]:
            v = v * 88 + _INDEX[ch]
        out += v.to_bytes(4, "big")
    tail = text[full:]
    if tail:
        v = 0
        for ch in tail:
            v = v * 88 + _INDEX[ch]
        out += v.to_bytes(len(tail) - 1, "big")
    return bytes(out)


def viewer_script_hashes(index_html: str) -> list[str]:
    """CSP sources for the scripts of viser's client: each inline script of the file, and the
    script the loader injects (unpacked here as the loader unpacks it). Raises ValueError
    when the file is not laid out as expected (another viser version)."""
    import zstandard

    scripts = re.findall(r"<script([^>]*)>(.*?)</script>", index_html, re.S)
    if not scripts:
        raise ValueError("no inline script")
    sources = []
    for attributes, body in scripts:
        sources.append(_sha256(body))
        packed = re.search(r'data-p="([^"]*)"', attributes)
        if packed is None:
            continue
        sizes = dict(re.findall(r'data-(ss|cs)="(\d+)"', attributes))
        if set(sizes) != {"ss", "cs"}:
            raise ValueError("a packed script without its sizes")
        style_bytes, code_bytes = int(sizes["ss"]), int(sizes["cs"])
        raw = zstandard.ZstdDecompressor().decompress(
            _base88(html.unescape(packed.group(1))), max_output_size=style_bytes + code_bytes
        )
        if len(raw) != style_bytes + code_bytes:
            raise ValueError("the packed script's size does not match")
        sources.append(_sha256(raw[style_bytes:].decode("utf-8")))
    return sources


@cache
def _viewer_sources(path: str) -> str:
    try:
        hashes = viewer_script_hashes(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError, KeyError) as exc:
        log.warning(
            "the 3D view's scripts could not be hashed (%s): its page allows inline scripts", exc
        )
        return "'unsafe-inline'"
    return " ".join(hashes)


def _viewer_index() -> str | None:
    try:
        from app.live.viewer import CLIENT_INDEX
    except ImportError:  # viser is not installed: no 3D view
        return None
    return str(CLIENT_INDEX)


def _host_sources(scope: MutableMapping[str, Any]) -> str:
    """ws: and wss: of the Host the request named (already checked by HostCheck), for
    browsers whose 'self' does not cover websockets."""
    for key, value in scope.get("headers", []):
        if key == b"host":
            host = bytes(value).decode("latin-1").strip()
            if _HOST.fullmatch(host):
                return f" ws://{host} wss://{host}"
            break
    return ""


def page_policy(scope: MutableMapping[str, Any]) -> str:
    return (
        "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
        f"font-src 'self'; connect-src 'self'{_host_sources(scope)}; frame-src 'self'; "
        f"worker-src 'self'; {_COMMON}"
    )


def viewer_policy(scope: MutableMapping[str, Any], scripts: str) -> str:
    return (
        f"default-src 'self'; script-src 'self' {scripts} 'wasm-unsafe-eval' 'unsafe-eval'; "
        "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; font-src 'self' data:; "
        f"connect-src 'self'{_host_sources(scope)} data: blob:; worker-src 'self' blob: data:; "
        f"{_COMMON}"
    )


def docs_policy() -> str:
    return (
        f"default-src 'self'; script-src 'self' {DOCS_CDN} 'unsafe-inline'; "
        f"style-src 'self' {DOCS_CDN} 'unsafe-inline'; img-src 'self' data: "
        f"https://fastapi.tiangolo.com; font-src 'self' data:; worker-src 'self' blob:; "
        f"connect-src 'self'; {_COMMON}"
    )


def policy_for(viewer: bool = True) -> Callable[[MutableMapping[str, Any]], str]:
    """The function SecurityHeaders calls: the policy of a request by its path (below the
    proxy's root_path). With `viewer`, the 3D view's hashes are computed here, once."""
    index = _viewer_index() if viewer else None
    scripts = _viewer_sources(index) if index is not None else None

    def policy(scope: MutableMapping[str, Any]) -> str:
        path, prefix = scope.get("path", ""), scope.get("root_path", "")
        if prefix and path.startswith(prefix):
            path = path[len(prefix) :]
        if scripts is not None and path.startswith("/viser/"):
            return viewer_policy(scope, scripts)
        if path in ("/docs", "/redoc", "/docs/oauth2-redirect"):
            return docs_policy()
        return page_policy(scope)

    return policy
