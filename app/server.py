"""Start the web app with uvicorn (filled in by the knowledge-base library)."""


def serve(host: str | None = None, port: int | None = None, db_url: str | None = None) -> int:
    raise NotImplementedError("the web app comes with the knowledge-base library")
