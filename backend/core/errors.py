"""The one error of the service: an HTTP status and a message that names the problem.

Services raise it, the app turns it into ``{"detail": ...}`` answers (``backend.api.app``), and
the multipart reader raises it too: an upload refused while it streams in is the same error.
"""

from __future__ import annotations


class ServiceError(Exception):
    """A request that cannot be done; ``status_code`` and ``detail`` become the answer."""

    def __init__(self, status_code: int, detail: str) -> None:
        super().__init__(detail)
        self.status_code = status_code
        self.detail = detail


def not_found(what: str, ident: int | str) -> ServiceError:
    return ServiceError(404, f"{what} {ident} does not exist")
