"""Schemathesis against the OpenAPI schema: every operation, every role, generated input.

Each generated request goes to the app once per role (mover, operator, admin). Checked: no
answer is a 5xx; every answer's status and content type are ones the schema documents (errors
are ``application/problem+json``, documented on every route); 2xx JSON answers match their
schema. The sample is bounded (``TW_SCHEMATHESIS_EXAMPLES`` per operation, 12 by default) so
CI stays fast; raise it for a longer probe.

The probe runs on a stack of its own: its generated requests revoke tokens, replace references
and trip the failed-authentication throttle, which must not leak into the other tests' world.
"""

from __future__ import annotations

import os
import traceback
from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, Phase, given, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from backend.api.app import create_app
from tests.backend.stack import MODES, Stack, auth, make_stack

EXAMPLES = int(os.environ.get("TW_SCHEMATHESIS_EXAMPLES", "12"))
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
]


@pytest.fixture(scope="module", params=MODES)
def stack(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Stack]:
    """This module's own stack (overrides the session's): see the module docstring."""
    with make_stack(request.param, tmp_path_factory.mktemp(f"fuzz-{request.param}")) as s:
        yield s


@pytest.fixture(scope="module")
def client(stack: Stack) -> Iterator[TestClient]:
    with TestClient(create_app(stack.settings)) as c:
        yield c


@pytest.fixture(scope="module")
def api(client: TestClient, stack: Stack) -> Iterator[Any]:
    """The schema of the running app (its lifespan is the ``client``'s)."""
    yield schemathesis.openapi.from_asgi("/openapi.json", client.app)


@pytest.fixture(scope="module")
def callers(stack: Stack) -> dict[str, str]:
    """Tokens of their own: a generated DELETE /tokens/{id} may revoke one; it is made again."""
    return {
        role: stack.token(role, f"schemathesis {role}") for role in ("mover", "operator", "admin")
    }


def test_no_operation_fails_or_leaves_its_contract(
    api: Any, callers: dict[str, str], stack: Stack, client: TestClient
) -> None:
    # Schemathesis's own pytest plugin does not load with this pytest: one hypothesis run per
    # operation, driven here, with every failure collected and shown at the end.
    failures: list[str] = []
    operations = 0
    for result in api.get_all_operations():
        operation = result.ok()
        operations += 1

        @given(case=operation.as_strategy())
        @settings(
            max_examples=EXAMPLES,
            deadline=None,
            derandomize=True,
            database=None,
            # No shrinking: a failing case is reported as generated. Shrinking one replays it
            # hundreds of times through the whole stack (minutes per failure on PostgreSQL).
            phases=[Phase.explicit, Phase.generate],
            suppress_health_check=list(HealthCheck),
        )
        def probe(case: Any) -> None:
            for role in ("mover", "operator", "admin"):
                secret = callers[role]
                if client.get("/api/v1/auth/me", headers=auth(secret)).status_code == 401:
                    secret = callers[role] = stack.token(role, f"schemathesis {role} again")
                case.call_and_validate(headers=auth(secret), checks=CHECKS)

        try:
            probe()
        except Exception as exc:  # a failing check: keep going, report every operation
            text = "".join(traceback.format_exception_only(exc)).strip()
            failures.append(f"{operation.label}: {text[:1500]}")
    assert operations >= 50
    assert not failures, "\n\n".join(failures)
