"""Tokens: admins create and revoke them; any token can ask who it is."""

import sqlalchemy as sa
from fastapi import APIRouter

from backend.api.deps import AdminUser, CurrentUser, Id, Limit, SessionDep, Skip
from backend.api.edge import BoundedRoute
from backend.core.db import get_or_404, page
from backend.core.security import create_token
from backend.models import ApiToken, utcnow
from backend.schemas import TokenCreate, TokenCreatedPublic, TokenPublic, TokensPublic

router = APIRouter(tags=["tokens"], route_class=BoundedRoute)


@router.get("/auth/me", response_model=TokenPublic)
def who_am_i(token: CurrentUser) -> TokenPublic:
    """The calling token (the dashboard signs in with this)."""
    return TokenPublic.model_validate(token)


@router.post("/tokens", response_model=TokenCreatedPublic, status_code=201)
def create(session: SessionDep, _: AdminUser, data: TokenCreate) -> TokenCreatedPublic:
    token, secret = create_token(session, role=data.role, name=data.name)
    session.commit()
    return TokenCreatedPublic(**TokenPublic.model_validate(token).model_dump(), token=secret)


@router.get("/tokens", response_model=TokensPublic)
def list_tokens(
    session: SessionDep, _: AdminUser, skip: Skip = 0, limit: Limit = 100
) -> TokensPublic:
    rows, count = page(session, sa.select(ApiToken).order_by(ApiToken.id), skip, limit)
    return TokensPublic(data=[TokenPublic.model_validate(t) for t in rows], count=count)


@router.delete("/tokens/{token_id}", response_model=TokenPublic)
def revoke(session: SessionDep, _: AdminUser, token_id: Id) -> TokenPublic:
    token = get_or_404(session, ApiToken, token_id)
    if token.revoked_at is None:
        token.revoked_at = utcnow()
        session.commit()
    return TokenPublic.model_validate(token)
