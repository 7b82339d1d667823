"""The REST API's routers, one per resource, mounted under /api by `app.main.create_app`."""
