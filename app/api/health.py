"""GET /api/health: 200 when the app and its database answer."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import Store
from app.errors import COMMON_RESPONSES
from app.schemas import Health

router = APIRouter(prefix="/api", tags=["health"], responses=COMMON_RESPONSES)


@router.get("/health", summary="The app and its database answer")
def health(store: Store) -> Health:
    revision = store.schema_revision()
    return Health(status="ok", database=store.backend, schema_revision=revision)
