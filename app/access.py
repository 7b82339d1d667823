"""The token rule: who may write to the shared library and see every live session.

With `EXPERTPID_INSTRUCTOR_TOKEN` set, the routes that depend on `require_instructor` need
`Authorization: Bearer <token>`: 401 (with `WWW-Authenticate`) without it, 403 with another
token. The comparison takes the same time whatever the token sent (hmac.compare_digest).
Without a token the app runs open, as on a laptop: everyone is the instructor.
"""

from __future__ import annotations

import hmac
import logging
from typing import Any

from fastapi import Depends, Request

from app.errors import ApiError, Problem
from app.settings import Settings

log = logging.getLogger("uvicorn.error")  # the server's own log, which uvicorn configures

REALM = 'Bearer realm="expertpid"'

INSTRUCTOR_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: {"model": Problem, "description": "The instructor token is required (Bearer)"},
    403: {"model": Problem, "description": "The token sent is not the instructor's"},
}


def token_matches(expected: str, sent: str) -> bool:
    """Constant-time comparison of the token sent with the configured one."""
    return hmac.compare_digest(expected.encode("utf-8"), sent.encode("utf-8"))


def is_instructor(settings: Settings, authorization: str | None) -> bool:
    """Whether a request with this Authorization header acts as the instructor (always,
    when no token is configured)."""
    if settings.instructor_token is None:
        return True
    scheme, _, credentials = (authorization or "").partition(" ")
    if scheme.lower() != "bearer" or not credentials.strip():
        return False
    return token_matches(settings.instructor_token.get_secret_value(), credentials.strip())


def exempt_from_shares(settings: Settings, authorization: str | None) -> bool:
    """Whether a request is free of the clients' shares (quotas, rates, the request pace):
    it carries the instructor's token, and one is configured (in open mode everyone would be
    the instructor, so nobody is exempt)."""
    return settings.instructor_token is not None and is_instructor(settings, authorization)


def require_instructor(request: Request) -> None:
    """A dependency of every write to the shared library and of the instructors' lists.

    It reads the header itself rather than declaring a security scheme: the OpenAPI schema
    is the same with and without a token configured, and says 401 and 403 where they can
    happen."""
    settings: Settings = request.app.state.settings
    if settings.instructor_token is None:
        return
    scheme, _, sent = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not sent.strip():
        raise ApiError(
            401,
            ["Authorization (header): the instructor token is required (Bearer <token>)"],
            {"WWW-Authenticate": REALM},
        )
    if not token_matches(settings.instructor_token.get_secret_value(), sent.strip()):
        raise ApiError(403, ["Authorization (header): this is not the instructor token"])


InstructorOnly = Depends(require_instructor)
"""`dependencies=[InstructorOnly]` on a route: the token rule above."""


def announce_mode(settings: Settings) -> None:
    """One log line at start: whether the library is open to every client."""
    if settings.instructor_token is None:
        log.warning(
            "no EXPERTPID_INSTRUCTOR_TOKEN: open mode, every client may write to the library "
            "and list every session"
        )
    else:
        log.info("instructor token set: library writes and the list of sessions need it")
