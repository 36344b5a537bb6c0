"""The viewer's only way to the data: the TubeWatch API over HTTP, authorised by a viewer ticket.

The viewer holds no token and no secret. Each browser brings a ticket (the viewer link the
dashboard got from ``POST /api/v1/comparisons/{id}/viewer-link``); the viewer passes it on in
``X-Viewer-Ticket`` and the API decides.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import httpx

from tubewatch.io.viewer import TICKET_HEADER, ViewerArtefact


class TicketRefusedError(Exception):
    """The API did not accept the ticket (forged, expired, revoked) or has no such comparison."""


@dataclass(frozen=True)
class ViewerData:
    """A comparison as the API returned it: the session JSON and the viewer artefact."""

    session: dict[str, Any]
    artefact: ViewerArtefact


class ViewerApi:
    """A small client of the API's viewer routes, with a cache of recent NPZs by content hash."""

    def __init__(self, base_url: str, timeout_s: float = 60.0, cache_size: int = 2) -> None:
        self.base_url = base_url.rstrip("/")
        self._http = httpx.Client(base_url=self.base_url, timeout=timeout_s)
        self._cache: OrderedDict[str, ViewerArtefact] = OrderedDict()
        self._cache_size = cache_size
        self._lock = threading.Lock()  # viser runs connect callbacks on a thread pool

    def close(self) -> None:
        self._http.close()

    def session(self, ticket: str) -> dict[str, Any]:
        """The comparison a ticket opens; raises :class:`TicketRefusedError` when it opens none."""
        r = self._http.get("/api/v1/viewer/session", headers={TICKET_HEADER: ticket})
        if r.status_code in (401, 403, 404, 409):
            raise TicketRefusedError(_detail(r))
        r.raise_for_status()
        session: dict[str, Any] = r.json()
        return session

    def load(self, ticket: str) -> ViewerData:
        """Session and artefact; the artefact comes from the cache when its hash is known."""
        session = self.session(ticket)
        sha = str(session["viewer_sha256"])
        with self._lock:
            artefact = self._cache.get(sha)
        if artefact is None:
            r = self._http.get("/api/v1/viewer/viewer.npz", headers={TICKET_HEADER: ticket})
            if r.status_code in (401, 403, 404, 409):
                raise TicketRefusedError(_detail(r))
            r.raise_for_status()
            artefact = ViewerArtefact.read(r.content)
        with self._lock:
            self._cache[sha] = artefact
            self._cache.move_to_end(sha)
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return ViewerData(session, artefact)


def _detail(r: httpx.Response) -> str:
    try:
        return str(r.json().get("detail", r.text))
    except ValueError:
        return r.text[:200]
