"""GET /api/whoami: the role a request acts in, 200 for everyone. The page checks a token here
before it keeps it (a wrong one changes nothing), and asks here, not by probing an instructor's
route, whether to show the instructor's panel (so a student's page load logs no 401)."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Request
from pydantic import BaseModel, Field

from app.access import is_instructor

router = APIRouter(prefix="/api", tags=["access"])


class WhoAmI(BaseModel):
    role: Literal["instructor", "student"] = Field(
        description="instructor: may write to the shared library and list every session"
    )
    open: bool = Field(description="no instructor token is set on this server: all instruct")
    token: Literal["none", "accepted", "refused"] = Field(
        description="what became of the Bearer token this request sent"
    )


@router.get("/whoami", summary="the role this request acts in (200 for everyone)")
def whoami(request: Request) -> WhoAmI:
    settings = request.app.state.settings
    authorization = request.headers.get("authorization")
    instructor = is_instructor(settings, authorization)
    scheme, _, sent = (authorization or "").partition(" ")
    has_token = scheme.lower() == "bearer" and bool(sent.strip())
    open_mode = settings.instructor_token is None
    if not has_token:
        token: Literal["none", "accepted", "refused"] = "none"
    elif open_mode or instructor:
        token = "accepted"
    else:
        token = "refused"
    return WhoAmI(role="instructor" if instructor else "student", open=open_mode, token=token)
