"""FastAPI dependencies: the service context, the session, the caller's token and role, a
viewer ticket, and the runs the stream holds."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Annotated

from fastapi import Depends, Header, HTTPException, Query, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from backend.core.context import ServiceContext
from backend.core.errors import ServiceError
from backend.core.security import VerifiedTicket, allows, authenticate, verify_ticket
from backend.models import ApiToken
from backend.services.stream import RunRegistry
from tubewatch.io.viewer import TICKET_HEADER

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


def get_current_token(
    session: SessionDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
) -> ApiToken:
    """The caller's token; 401 without one or with an unknown or revoked one."""
    challenge = {"WWW-Authenticate": "Bearer"}
    if credentials is None or credentials.scheme.lower() != "bearer":
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing bearer token", challenge)
    token = authenticate(session, credentials.credentials)
    if token is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "invalid or revoked token", challenge)
    return token


CurrentUser = Annotated[ApiToken, Depends(get_current_token)]


def require(*roles: str) -> Callable[[ApiToken], ApiToken]:
    """A dependency admitting the given roles (and admin); 403 for any other role."""

    def check(token: CurrentUser) -> ApiToken:
        if not allows(token.role, roles):
            wanted = " or ".join((*roles, "admin") if "admin" not in roles else roles)
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                f"this needs the {wanted} role; the token is {token.role}",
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


Skip = Annotated[int, Query(ge=0, description="rows to skip")]
Limit = Annotated[int, Query(ge=1, le=1000, description="rows to return")]
