"""The cell's web page, HTTP API (``/api/v1/...``, docs/http.md) and Prometheus metrics, served
by ``wocfd serve`` on the daemon's event loop (:class:`WebFace`)."""

from .app import WebFace

__all__ = ["WebFace"]
