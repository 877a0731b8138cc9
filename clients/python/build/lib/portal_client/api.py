"""A client for the portal's JSON API (``/api/openapi.json`` describes every route)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any, Iterator

import requests
from tqdm import tqdm

from . import __version__, config

USER_AGENT = f"portal-client/{__version__}"
# Idempotent requests are retried on any 5xx; uploads only when nothing can have been stored.
RETRY_STATUS_ANY = {500, 502, 503, 504}
RETRY_STATUS_UPLOAD = {502, 503, 504}


class ApiError(Exception):
    """An error answer of the portal: its HTTP status, machine-readable code and message."""

    def __init__(self, status: int, code: str, message: str, url: str = ""):
        super().__init__(f"{message} (HTTP {status}, {code})")
        self.status = status
        self.code = code
        self.message = message
        self.url = url

    @classmethod
    def from_response(cls, res: requests.Response) -> "ApiError":
        code, message = "http_error", ""
        try:
            body = res.json()
            code, message = str(body.get("code", code)), str(body.get("error", ""))
        except ValueError:
            message = res.text.strip()[:500]
        if not message:
            message = res.reason or "request failed"
        return cls(res.status_code, code, message, res.url)


class NotSignedIn(ApiError):
    pass


class _PackageBody:
    """A package file streamed from disk as the request's whole body, with a known length, so
    a large package is never held in memory, the portal writes it to disk without parsing a
    form, and the upload can show progress."""

    content_type = "application/octet-stream"

    def __init__(self, path: Path, progress: bool):
        self._path = path
        self._size = path.stat().st_size
        self._progress = progress
        self._file = None
        self._reset()

    def _reset(self):
        if self._file is not None:
            self._file.close()
        self._file = open(self._path, "rb")
        self._bar = tqdm(total=self._size, unit="B", unit_scale=True, desc=f"upload {self._path.name}",
                         disable=not self._progress, leave=False)

    def __len__(self) -> int:
        return self._size

    def read(self, n: int = -1) -> bytes:
        chunk = self._file.read(n if n is not None and n >= 0 else 1 << 20)
        self._bar.update(len(chunk))
        if not chunk:
            self._file.close()
            self._bar.close()
        return chunk


class Client:
    """The portal's API. ``url`` and ``token`` default to :func:`portal_client.config.load`."""

    def __init__(self, url: str | None = None, token: str | None = None, *, retries: int = 3,
                 timeout: float = 120.0, progress: bool | None = None):
        settings = config.load(url, token)
        self.url = settings.url
        self.token = settings.token
        self.retries = retries
        self.timeout = timeout
        self.progress = progress if progress is not None else os.isatty(2)
        self.session = requests.Session()
        self.session.headers["User-Agent"] = USER_AGENT
        if self.token:
            self.session.headers["Authorization"] = f"Bearer {self.token}"

    # -- plumbing -------------------------------------------------------------------------

    def _url(self, path: str) -> str:
        return path if path.startswith(("http://", "https://")) else f"{self.url}{path}"

    def request(self, method: str, path: str, *, upload: bool = False, ok=(200,), **kw) -> requests.Response:
        """One request with retries: idempotent ones on any 5xx and on connection errors,
        uploads only on gateway errors and refused connections, where nothing was stored."""
        kw.setdefault("timeout", self.timeout)
        retry_on = RETRY_STATUS_UPLOAD if upload else RETRY_STATUS_ANY
        body = kw.get("data")
        for attempt in range(self.retries + 1):
            last = attempt == self.retries
            if attempt and isinstance(body, _PackageBody):
                body._reset()
            try:
                res = self.session.request(method, self._url(path), **kw)
            except requests.ConnectionError as e:
                if last or (upload and not _refused(e)):
                    raise ConnectionError(f"cannot reach the portal at {self.url}: {e}") from e
                time.sleep(_backoff(attempt))
                continue
            busy = upload and res.status_code == 429 and _code(res) == "uploads_busy"
            if (res.status_code in retry_on or busy) and not last:
                res.close()
                time.sleep(_backoff(attempt, res.headers.get("Retry-After")))
                continue
            if res.status_code not in ok:
                err = ApiError.from_response(res)
                if res.status_code == 401:
                    raise NotSignedIn(err.status, err.code, err.message + _token_hint(self.token), err.url)
                raise err
            return res
        raise AssertionError("unreachable")

    def get_json(self, path: str, **kw) -> Any:
        return self.request("GET", path, **kw).json()

    def _upload(self, path: str, fields: dict[str, str], package: str | os.PathLike, ok) -> Any:
        package = Path(package)
        if not package.is_file():
            raise FileNotFoundError(f"no package file at {package}")
        # The package is the body and the fields go in the query string (the portal's raw
        # upload): no form to build here or to parse there.
        body = _PackageBody(package, self.progress)
        res = self.request("POST", path, upload=True, ok=ok, data=body, params=fields,
                           headers={"Content-Type": body.content_type})
        return res.json()

    # -- account --------------------------------------------------------------------------

    def me(self) -> dict:
        return self.get_json("/api/v1/me")

    # -- datasets ---------------------------------------------------------------------------

    def releases(self) -> list[dict]:
        return self.get_json("/api/v1/datasets")

    def release(self, name: str, version: str) -> dict:
        return self.get_json(f"/api/v1/datasets/{name}/{version}")

    # -- submissions ------------------------------------------------------------------------

    def validate(self, package, task: str, cell_class: str = "") -> dict:
        """The portal's upload checks without a submission: stores nothing, costs no quota.
        Raises :class:`ApiError` (422) with the portal's reason for a broken package."""
        fields = {"task": task}
        if cell_class:
            fields["cell_class"] = cell_class
        return self._upload("/api/v1/submissions/validate", fields, package, ok=(200,))

    def submit(self, package, task: str, name: str, *, method: str = "", representation: str = "",
               description: str = "", paper_url: str = "", code_url: str = "", anonymous: bool = False,
               cell_class: str = "", private: bool = False, allow_duplicate: bool = False) -> dict:
        """Enters a package. The portal refuses (409, code ``duplicate_package``) a package you
        entered on this board already, naming that entry, unless ``allow_duplicate``."""
        fields = {"task": task, "name": name, "method": method, "representation": representation,
                  "description": description, "paper_url": paper_url, "code_url": code_url,
                  "anonymous": "true" if anonymous else "false",
                  "visibility": "private" if private else "public",
                  "allow_duplicate": "true" if allow_duplicate else "false"}
        if cell_class:
            fields["cell_class"] = cell_class
        return self._upload("/api/v1/submissions", fields, package, ok=(201,))

    def submission(self, submission_id: int) -> dict:
        return self.get_json(f"/api/v1/submissions/{int(submission_id)}")

    def withdraw(self, submission_id: int) -> dict:
        """Takes a finished public entry off the leaderboard (it stays visible to you and admins)."""
        return self.request("POST", f"/api/v1/submissions/{int(submission_id)}/withdraw").json()

    def submissions(self) -> list[dict]:
        return self.get_json("/api/v1/submissions")

    def cancel(self, submission_id: int) -> dict:
        return self.request("POST", f"/api/v1/submissions/{int(submission_id)}/cancel").json()

    def events(self, submission_id: int) -> Iterator[dict]:
        """The submission's live status (server-sent events): one dict per change, ending
        when the submission does. Reconnects if the stream drops before the end."""
        while True:
            res = self.request("GET", f"/api/v1/submissions/{int(submission_id)}/events", stream=True,
                               timeout=(10, 60), headers={"Accept": "text/event-stream"})
            status = None
            try:
                for status in _sse(res):
                    yield status
            except (requests.ConnectionError, requests.exceptions.ChunkedEncodingError):
                pass
            finally:
                res.close()
            if status is not None and status.get("state") not in ACTIVE_STATES:
                return
            time.sleep(1)

    def leaderboard(self, task: str, cell_class: str = "") -> dict:
        params = {"cell_class": cell_class} if cell_class else {}
        return self.get_json(f"/api/v1/leaderboard/{task}", params=params)


ACTIVE_STATES = {"validating", "queued", "running"}


def _sse(res: requests.Response) -> Iterator[dict]:
    event, data = "message", []
    for line in res.iter_lines(decode_unicode=True):
        if line is None:
            continue
        if line == "":
            if data and event == "status":
                yield json.loads("\n".join(data))
            event, data = "message", []
        elif line.startswith(":"):
            continue
        else:
            name, _, value = line.partition(":")
            value = value[1:] if value.startswith(" ") else value
            if name == "event":
                event = value
            elif name == "data":
                data.append(value)


def _code(res: requests.Response) -> str:
    try:
        return str(res.json().get("code", ""))
    except ValueError:
        return ""


def _refused(e: Exception) -> bool:
    return "Connection refused" in str(e) or "NewConnectionError" in str(e)


def _backoff(attempt: int, retry_after: str | None = None) -> float:
    if retry_after and retry_after.isdigit():
        return min(float(retry_after), 60.0)
    return min(0.5 * 2 ** attempt, 10.0)


def _token_hint(token: str | None) -> str:
    if not token:
        return ("; no token is set: create one on your account page and put it in PORTAL_TOKEN "
                "or run `portal-client login`")
    return "; the token was refused (revoked, expired or mistyped?)"
