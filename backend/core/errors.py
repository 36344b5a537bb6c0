"""The one error of the service: an HTTP status, a stable problem type and a message that names
the problem.

Services raise it, the app turns it into ``application/problem+json`` answers (RFC 9457,
``backend.api.problems``), and the multipart reader raises it too: an upload refused while it
streams in is the same error. ``problem`` is the last part of the answer's ``type`` URI
(``urn:tubewatch:problem:<problem>``): clients branch on it, never on the wording of ``detail``.
"""

from __future__ import annotations

from collections.abc import Mapping

PROBLEM_BASE = "urn:tubewatch:problem:"

DEFAULT_PROBLEMS = {
    400: "bad-request",
    401: "unauthorized",
    403: "forbidden",
    404: "not-found",
    405: "method-not-allowed",
    408: "request-timeout",
    409: "conflict",
    413: "too-large",
    415: "unsupported-media-type",
    422: "invalid-input",
    429: "too-many-requests",
    500: "server-error",
    503: "unavailable",
    507: "storage-full",
}
"""The problem type of each status when the raiser names none more specific."""


class ServiceError(Exception):
    """A request that cannot be done; ``status_code``, ``problem`` and ``detail`` become the
    answer, ``headers`` (e.g. ``Retry-After``) go with it."""

    def __init__(
        self,
        status_code: int,
        detail: str,
        *,
        problem: str | None = None,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status_code = status_code
        self.detail = detail
        self.problem = problem or DEFAULT_PROBLEMS.get(status_code, "error")
        self.headers = dict(headers or {})


def not_found(what: str, ident: int | str) -> ServiceError:
    return ServiceError(404, f"{what} {ident} does not exist")
