"""The API's docs work on a plant network without internet: Swagger UI and ReDoc come from the
package's own assets, the docs pages' policy lets the browser load nothing from elsewhere, and
/ sends a browser to the dashboard."""

from __future__ import annotations

import re

from fastapi.testclient import TestClient


def _sources(html: str) -> list[str]:
    return re.findall(r"""(?:src|href)\s*[=:]\s*["']([^"']+)["']""", html)


def test_swagger_ui_and_redoc_load_only_from_this_server(client: TestClient) -> None:
    for page, script in (("/docs", "swagger-ui-bundle.js"), ("/redoc", "redoc.standalone.js")):
        r = client.get(page)
        assert r.status_code == 200, page
        sources = _sources(r.text)
        assert f"/docs/assets/{script}" in sources, (page, sources)
        assert not [s for s in sources if re.match(r"(https?:)?//", s)], (page, sources)
        csp = r.headers["content-security-policy"]
        assert "default-src 'self'" in csp and "frame-ancestors 'none'" in csp, csp
        for asset in (s for s in sources if s.startswith("/docs/assets/")):
            got = client.get(asset)
            assert got.status_code == 200 and len(got.content) > 1000, asset
    js = client.get("/docs/assets/swagger-ui-bundle.js")
    assert "javascript" in js.headers["content-type"] and b"SwaggerUIBundle" in js.content
    assert b"Redoc" in client.get("/docs/assets/redoc.standalone.js").content
    assert client.get("/docs/oauth2-redirect").status_code == 200
    # The schema the pages read is this API's.
    assert client.get("/openapi.json").json()["info"]["title"] == "TubeWatch"


def test_the_root_sends_a_browser_to_the_dashboard(client: TestClient) -> None:
    r = client.get("/", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/dashboard/"
    page = client.get("/")  # followed
    assert page.status_code == 200 and "<html" in page.text.lower()
    assert str(page.url).endswith("/dashboard/")
    assert client.head("/", follow_redirects=False).status_code == 307
