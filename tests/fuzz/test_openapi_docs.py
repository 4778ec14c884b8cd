"""The OpenAPI documents describe the error bodies the services really send (fast
checks of :func:`services.common.http.document_errors`; the fuzz modules check every
answer against them)."""

from __future__ import annotations

import jsonschema_rs
import pytest
from fastapi.testclient import TestClient

from services.common.http import PUBLIC_PATHS, ClientError, create_app
from services.common.schemas import StepRequest
from services.common.settings import SimWorkerSettings
from services.sim_worker.app import create_sim_app

METHODS = {"get", "post", "put", "delete", "patch"}


def operations(doc: dict):
    for path, item in doc["paths"].items():
        for method, op in item.items():
            if method in METHODS:
                yield path, method, op


def body_schema(doc: dict, path: str, method: str, status: int) -> dict:
    response = doc["paths"][path][method]["responses"][str(status)]
    return response["content"]["application/json"]["schema"]


def validates(doc: dict, schema: dict, body) -> bool:
    return jsonschema_rs.validator_for({**schema, "components": doc["components"]}).is_valid(body)


@pytest.fixture(scope="module")
def sim_doc() -> dict:
    return create_sim_app(SimWorkerSettings(port=0)).openapi()


def test_no_route_documents_fastapis_validation_error(sim_doc) -> None:
    assert "HTTPValidationError" not in sim_doc["components"]["schemas"]
    assert "HTTPValidationError" not in str(sim_doc)
    assert body_schema(sim_doc, "/v1/step", "post", 422)["anyOf"][0] == {
        "$ref": "#/components/schemas/ValidationErrorResponse"}


def test_every_error_response_has_our_error_body(sim_doc) -> None:
    for path, method, op in operations(sim_doc):
        for code, response in op["responses"].items():
            if code[0] in "45" and not (path == "/readyz" and code == "503"):
                assert "application/json" in response.get("content", {}), (path, method, code)
        assert {"413", "500"} <= set(op["responses"]), (path, method)
        assert ("503" in op["responses"]) == (path not in PUBLIC_PATHS or path == "/readyz"), (path, method)
        assert "401" not in op["responses"], (path, method)  # no token set


def test_503_documents_retry_after(sim_doc) -> None:
    response = sim_doc["paths"]["/v1/step"]["post"]["responses"]["503"]
    assert response["headers"]["Retry-After"]["required"] is True


def test_401_is_documented_behind_the_token_only() -> None:
    doc = create_sim_app(SimWorkerSettings(port=0, auth_token="t")).openapi()
    for path, method, op in operations(doc):
        assert ("401" in op["responses"]) == (path not in PUBLIC_PATHS), (path, method)


def test_the_documented_schemas_accept_the_real_error_bodies() -> None:
    app = create_app("docs-test", "0", SimWorkerSettings(port=0, max_body_bytes=1024))

    @app.post("/v1/step")
    def step(req: StepRequest) -> dict:
        raise ClientError(409, "taken", {"got": req.action})

    @app.get("/v1/items/{item_id}", responses={409: {"description": "conflict"}})
    def item(item_id: str) -> dict:
        raise ClientError(404, f"no item {item_id!r}")

    doc = app.openapi()
    client = TestClient(app)
    malformed = client.post("/v1/step", content=b'{"task": {"seed": -1}, "state": "", "extra": Infinity}',
                            headers={"content-type": "application/json"})
    assert malformed.status_code == 422
    assert validates(doc, body_schema(doc, "/v1/step", "post", 422), malformed.json())
    assert not validates(doc, body_schema(doc, "/v1/step", "post", 422), {"detail": []})  # FastAPI's shape
    undecodable = client.post("/v1/step", content=b"h\xcc\xfe", headers={"content-type": "application/json"})
    assert undecodable.status_code == 400
    assert validates(doc, body_schema(doc, "/v1/step", "post", 400), undecodable.json())
    too_large = client.post("/v1/step", content=b"x" * 2048, headers={"content-type": "application/json"})
    assert too_large.status_code == 413
    assert validates(doc, body_schema(doc, "/v1/step", "post", 413), too_large.json())
    missing = client.get("/v1/items/abc")
    assert missing.status_code == 404
    assert validates(doc, body_schema(doc, "/v1/items/{item_id}", "get", 404), missing.json())
    assert body_schema(doc, "/v1/items/{item_id}", "get", 409) == {"$ref": "#/components/schemas/ErrorResponse"}
