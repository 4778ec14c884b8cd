"""/docs and /redoc of every service load their scripts and styles from the service
itself (fastapi-offline's files), never a CDN, so they work offline."""

from __future__ import annotations

import os
import re
from html.parser import HTMLParser

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402

from services.common.http import DOCS_ASSETS_URL, PUBLIC_PATHS, create_app, docs_assets_dir  # noqa: E402
from services.common.settings import (  # noqa: E402
    DynamicsServerSettings,
    SimWorkerSettings,
    VLMServerSettings,
)

EXTERNAL = re.compile(r"^(https?:)?//", re.IGNORECASE)
MIN_ASSET_BYTES = 10_000  # the real bundles are 0.2 to 1.5 MB


def sim_app(**settings):
    from services.sim_worker.app import create_sim_app

    return create_sim_app(SimWorkerSettings(port=0, **settings))


def vlm_app(**settings):
    from services.vlm_server.app import create_vlm_app

    return create_vlm_app(VLMServerSettings(port=0, **settings))  # the model loads at start: not here


def dynamics_app(**settings):
    from services.dynamics_server.app import create_dynamics_app

    return create_dynamics_app(DynamicsServerSettings(port=0, **settings))


def orchestrator_app(**settings):
    from orchestrator.api import create_orchestrator_app
    from orchestrator.settings import OrchestratorSettings

    # Redis is reached only by routes and the lifespan (not started here): no Redis is needed
    return create_orchestrator_app(OrchestratorSettings(port=0, redis_url="redis://127.0.0.1:9/0", **settings))


SERVICES = {"sim_worker": sim_app, "vlm_server": vlm_app, "dynamics_server": dynamics_app,
            "orchestrator": orchestrator_app}


class _Assets(HTMLParser):
    """The URLs a page loads: ``(tag, rel, url)`` of every script src and link href."""

    def __init__(self) -> None:
        super().__init__()
        self.found: list[tuple[str, str, str]] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        values = dict(attrs)
        if tag == "script" and values.get("src"):
            self.found.append(("script", "", values["src"] or ""))
        elif tag == "link" and values.get("href"):
            self.found.append(("link", (values.get("rel") or "").lower(), values["href"] or ""))


def assets_of(html: str) -> list[tuple[str, str, str]]:
    parser = _Assets()
    parser.feed(html)
    return parser.found


@pytest.fixture(scope="module", params=sorted(SERVICES))
def client(request) -> TestClient:
    return TestClient(SERVICES[request.param]())


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_pages_load_their_scripts_and_styles_from_the_service(client: TestClient, page: str) -> None:
    resp = client.get(page)
    assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/html"), resp.text
    html = resp.text
    for host in ("cdn.jsdelivr.net", "unpkg.com", "fonts.googleapis.com", "fastapi.tiangolo.com"):
        assert host not in html, (page, host)
    found = assets_of(html)
    assert any(tag == "script" for tag, _, _ in found), found  # the page does load its bundle
    for tag, rel, url in found:
        assert not EXTERNAL.match(url), (page, url)
        assert url.startswith(DOCS_ASSETS_URL + "/"), (page, url)
        asset = client.get(url)
        assert asset.status_code == 200, (url, asset.status_code)
        kind = asset.headers["content-type"]
        if tag == "script":
            assert "javascript" in kind, (url, kind)
        elif "stylesheet" in rel:
            assert kind.startswith("text/css"), (url, kind)
        else:  # the favicon
            assert kind.startswith("image/"), (url, kind)
        if tag == "script" or "stylesheet" in rel:
            assert len(asset.content) > MIN_ASSET_BYTES, (url, len(asset.content))
    if page == "/docs":
        assert "/openapi.json" in html and "/docs/oauth2-redirect" in html
        redirect = client.get("/docs/oauth2-redirect")
        assert redirect.status_code == 200 and "oauth2" in redirect.text.lower()
        assert not any(EXTERNAL.match(url) for _, _, url in assets_of(redirect.text))
    else:
        assert 'spec-url="/openapi.json"' in html


def test_openapi_json_still_works_and_leaves_the_docs_routes_out(client: TestClient) -> None:
    resp = client.get("/openapi.json")
    assert resp.status_code == 200
    paths = resp.json()["paths"]
    assert "/healthz" in paths and any(path.startswith("/v1/") for path in paths)
    assert not any(path.startswith(("/docs", "/redoc")) for path in paths)


def test_the_assets_are_read_from_the_installed_package_not_the_repository() -> None:
    directory = docs_assets_dir()
    assert directory.name == "static" and directory.parent.name == "fastapi_offline"
    assert "site-packages" in directory.parts or "dist-packages" in directory.parts
    assert {p.name for p in directory.iterdir()} >= {"swagger-ui-bundle.js", "swagger-ui.css", "redoc.standalone.js"}


def test_a_missing_asset_is_a_404_not_a_traceback() -> None:
    client = TestClient(create_app("docs-test", "0"))
    resp = client.get(f"{DOCS_ASSETS_URL}/nope.js")
    assert resp.status_code == 404 and "error" in resp.json()


def test_behind_a_token_the_docs_need_it_as_before_and_the_probes_do_not() -> None:
    client = TestClient(sim_app(auth_token="secret"))
    urls = ["/docs", "/redoc", "/docs/oauth2-redirect", "/openapi.json", f"{DOCS_ASSETS_URL}/swagger-ui.css"]
    for url in urls:
        assert client.get(url).status_code == 401, url
        assert client.get(url, headers={"Authorization": "Bearer secret"}).status_code == 200, url
    for path in PUBLIC_PATHS - {"/readyz"}:  # /readyz may be 503 (no simulator started): not a 401 either way
        assert client.get(path).status_code == 200, path


def test_behind_a_proxy_prefix_the_pages_point_under_it() -> None:
    client = TestClient(create_app("docs-test", "0"), root_path="/api")
    for page in ("/docs", "/redoc"):
        urls = [url for _, _, url in assets_of(client.get(page).text)]
        assert urls and all(url.startswith(f"/api{DOCS_ASSETS_URL}/") for url in urls), (page, urls)
    assert "/api/openapi.json" in client.get("/docs").text
