"""A small HTTP client of the lab service's API (standard library ``urllib``): what ``twotank lab
submit`` uses, with the API token in the ``Authorization`` header (never in a URL or argv)."""

from __future__ import annotations

import json
import urllib.error
import urllib.request


class ClientError(RuntimeError):
    """The service refused a request (its message), or could not be reached."""


class LabClient:
    """Requests to the service at ``server`` (``http://HOST:PORT``) as the owner of ``token``."""

    def __init__(self, server: str, token: str, timeout_s: float = 30.0):
        self.server, self.token, self.timeout = server.rstrip("/"), token, timeout_s

    def _call(self, method: str, path: str, body: bytes | None = None) -> dict:
        req = urllib.request.Request(self.server + path, data=body, method=method,
                                     headers={"Authorization": f"Bearer {self.token}", "Accept": "application/json",
                                              "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as r:
                return json.loads(r.read() or b"{}")
        except urllib.error.HTTPError as e:
            try:
                msg = json.loads(e.read()).get("error", "")
            except ValueError:
                msg = ""
            raise ClientError(f"{method} {path}: {e.code} {msg or e.reason}") from None
        except urllib.error.URLError as e:
            raise ClientError(f"{self.server}: cannot reach the lab service ({e.reason})") from None

    def get_json(self, path: str) -> dict:
        return self._call("GET", path)

    def post_json(self, path: str, body: dict) -> dict:
        return self._call("POST", path, json.dumps(body).encode())
