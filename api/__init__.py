"""HTTP/WebSocket front of the tracking service: `create_app(settings)` builds the FastAPI app."""

from __future__ import annotations

__version__ = "0.1.0"


def create_app(settings=None):
    from api.app import create_app as _create_app

    return _create_app(settings)
