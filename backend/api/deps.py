"""FastAPI dependencies: the service context, the session, the caller's token and role, a
viewer ticket, and the runs the stream holds."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Annotated

from fastapi import Depends, Header, Path, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from backend.core.context import ServiceContext
from backend.core.errors import ServiceError
from backend.core.security import VerifiedTicket, allows, authenticate, verify_ticket
from backend.models import ApiToken
from backend.schemas import MAX_ID, MAX_SKIP
from backend.services.stream import RunRegistry
from tubewatch.io.viewer import TICKET_HEADER
from tubewatch.scan.protocol import RUN_ID_PATTERN

bearer = HTTPBearer(auto_error=False, description="`Authorization: Bearer tw_...`")


def get_context(request: Request) -> ServiceContext:
    ctx: ServiceContext = request.app.state.ctx
    return ctx


ContextDep = Annotated[ServiceContext, Depends(get_context)]


def get_runs(request: Request) -> RunRegistry:
    runs: RunRegistry = request.app.state.runs
    return runs


RunsDep = Annotated[RunRegistry, Depends(get_runs)]


def get_session(ctx: ContextDep) -> Iterator[Session]:
    with ctx.sessions() as session:
        yield session


SessionDep = Annotated[Session, Depends(get_session)]


def authenticate_client(
    ctx: ServiceContext, session: Session, secret: str, client: str
) -> ApiToken:
    """The live token of ``secret`` for a caller at address ``client``, within its limits.

    429 while the address has sent too many bad tokens this minute (its next tries are not even
    checked) or the token has made too many requests; 401 for an unknown or revoked token.
    """
    settings, limiter = ctx.settings, ctx.limiter
    if limiter.used("auth-failures", client, 60) >= settings.auth_failures_per_minute:
        left = max(1, math.ceil(limiter.seconds_left(60)))
        raise ServiceError(
            429,
            f"too many bad tokens from this address; try again in {left} s",
            problem="auth-throttled",
            headers={"Retry-After": str(left)},
        )
    token = authenticate(session, secret)
    if token is None:
        limiter.hit("auth-failures", client, settings.auth_failures_per_minute, 60)
        raise ServiceError(
            401, "invalid or revoked token", problem="bad-token", headers=BEARER_CHALLENGE
        )
    wait = limiter.hit("requests", str(token.id), settings.token_requests_per_minute, 60)
    if wait is not None:
        raise ServiceError(
            429,
            f"this token made more than {settings.token_requests_per_minute} requests this "
            "minute; slow down",
            problem="rate-limited",
            headers={"Retry-After": str(math.ceil(wait))},
        )
    return token


BEARER_CHALLENGE = {"WWW-Authenticate": "Bearer"}


def get_current_token(
    request: Request,
    ctx: ContextDep,
    session: SessionDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
) -> ApiToken:
    """The caller's token; 401 without one or with an unknown or revoked one, 429 when
    throttled."""
    if credentials is None or credentials.scheme.lower() != "bearer":
        raise ServiceError(
            401, "missing bearer token", problem="missing-token", headers=BEARER_CHALLENGE
        )
    client = request.client.host if request.client else "unknown"
    return authenticate_client(ctx, session, credentials.credentials, client)


CurrentUser = Annotated[ApiToken, Depends(get_current_token)]


def caller_is_admin(
    request: Request,
    ctx: ContextDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
) -> bool:
    """For public routes that say more to an admin: True for a live admin token; any other
    caller (none, a bad token, another role, a throttled address) is anonymous, never 401."""
    if credentials is None or credentials.scheme.lower() != "bearer":
        return False
    client = request.client.host if request.client else "unknown"
    try:
        with ctx.sessions() as session:
            token = authenticate_client(ctx, session, credentials.credentials, client)
            return token.role == "admin"
    except (ServiceError, SQLAlchemyError):
        return False


IsAdminDep = Annotated[bool, Depends(caller_is_admin)]


def require(*roles: str) -> Callable[[ApiToken], ApiToken]:
    """A dependency admitting the given roles (and admin); 403 for any other role."""

    def check(token: CurrentUser) -> ApiToken:
        if not allows(token.role, roles):
            wanted = " or ".join((*roles, "admin") if "admin" not in roles else roles)
            raise ServiceError(
                403,
                f"this needs the {wanted} role; the token is {token.role}",
                problem="wrong-role",
            )
        return token

    return check


AdminUser = Annotated[ApiToken, Depends(require("admin"))]
OperatorUser = Annotated[ApiToken, Depends(require("operator"))]
MoverUser = Annotated[ApiToken, Depends(require("mover"))]


def get_ticket(
    ctx: ContextDep,
    session: SessionDep,
    ticket: Annotated[str | None, Header(alias=TICKET_HEADER)] = None,
) -> VerifiedTicket:
    """The viewer ticket the caller presents; 401 without one or with a bad one."""
    if not ticket:
        raise ServiceError(401, f"missing {TICKET_HEADER}: open the viewer from the dashboard")
    return verify_ticket(ctx.settings, session, ticket)


TicketDep = Annotated[VerifiedTicket, Depends(get_ticket)]


Skip = Annotated[int, Query(ge=0, le=MAX_SKIP, description="rows to skip")]
Limit = Annotated[int, Query(ge=1, le=1000, description="rows to return")]
Id = Annotated[int, Path(ge=1, le=MAX_ID, description="a row's id")]
"""Every ``{..._id}`` of a path: within the database's 64-bit range, so 2^63 is 422, not 500."""
IdQuery = Annotated[int | None, Query(ge=1, le=MAX_ID)]
RunId = Annotated[str, Path(max_length=64, pattern=RUN_ID_PATTERN.pattern)]
