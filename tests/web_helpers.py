"""A small HTTP client for the web API tests (stdlib only)."""

from __future__ import annotations

import http.client
import json
import time


class Http:
    """Requests to one daemon's web port; ``source`` picks the client's loopback address."""

    def __init__(self, port: int, source: str = "127.0.0.1"):
        self.port = port
        self.source = source
        self.cookies: dict[str, str] = {}

    def request(self, method: str, path: str, body: bytes | dict | None = None,
                headers: dict[str, str] | None = None, timeout: float = 30.0):
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=timeout,
                                          source_address=(self.source, 0))
        try:
            hdrs = dict(headers or {})
            if isinstance(body, dict):
                body = json.dumps(body).encode()
                hdrs.setdefault("Content-Type", "application/json")
            if self.cookies:
                hdrs.setdefault("Cookie", "; ".join(f"{k}={v}" for k, v in self.cookies.items()))
            conn.putrequest(method, path, skip_accept_encoding=True,
                            skip_host=any(k.lower() == "host" for k in hdrs))
            for key, value in hdrs.items():
                conn.putheader(key, value)
            if body is not None:
                conn.putheader("Content-Length", str(len(body)))
            conn.endheaders(body)
            response = conn.getresponse()
            data = response.read()
            for value in response.headers.get_all("Set-Cookie") or []:
                name, _, rest = value.partition("=")
                self.cookies[name.strip()] = rest.split(";", 1)[0]
            return response.status, dict(response.headers), data
        finally:
            conn.close()

    def json(self, method: str, path: str, body=None, headers=None, expect: int = 200):
        status, _, data = self.request(method, path, body, headers)
        assert status == expect, (status, data[:300])
        return json.loads(data)

    def get_error(self, method: str, path: str, expect: int, body=None, headers=None) -> dict:
        """The ``error`` object of a refusal with HTTP status ``expect``."""
        return self.json(method, path, {} if body is None else body, headers,
                         expect=expect)["error"]

    def get(self, path: str, expect: int = 200):
        return self.json("GET", path, expect=expect)

    def wait_status(self, predicate, timeout: float = 120.0) -> dict:
        deadline = time.monotonic() + timeout
        doc = {}
        while time.monotonic() < deadline:
            doc = self.get("/api/v1/status")
            if predicate(doc):
                return doc
            time.sleep(0.1)
        raise TimeoutError(f"status never matched; last {doc}")
