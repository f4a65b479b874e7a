import pytest

from tests.service.api.payloads import dense_body

API, ADMIN = "api-secret", "admin-secret"


@pytest.fixture
def guarded(make_client):
    return make_client(api_token=API, admin_token=ADMIN)


def bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def test_allocate_needs_the_api_token(guarded):
    body = dense_body(3, 2)
    missing = guarded.post("/allocate", json=body)
    wrong = guarded.post("/allocate", json=body, headers=bearer("guess"))
    admin = guarded.post("/allocate", json=body, headers=bearer(ADMIN))
    basic = guarded.post("/allocate", json=body, headers={"Authorization": f"Basic {API}"})
    assert missing.status_code == basic.status_code == 401
    assert missing.headers["WWW-Authenticate"] == "Bearer"
    assert missing.json()["error"]["code"] == "unauthorized"
    assert wrong.status_code == admin.status_code == 403
    assert wrong.json()["error"]["code"] == "forbidden"
    assert guarded.post("/allocate", json=body, headers=bearer(API)).status_code == 200


@pytest.mark.parametrize(
    "method, path, admitted",
    [
        ("POST", "/finetune", 422),  # admitted, then refused: no scenarios to fine-tune on
        ("GET", "/finetune/abc", 404),
        ("DELETE", "/finetune/abc", 404),
        ("POST", "/models/1/activate", 200),
    ],
)
def test_admin_routes_need_the_admin_token(guarded, method, path, admitted):
    assert guarded.request(method, path).status_code == 401
    assert guarded.request(method, path, headers=bearer(API)).status_code == 403
    assert guarded.request(method, path, headers=bearer(ADMIN)).status_code == admitted


def test_auth_is_checked_before_the_body(guarded):
    response = guarded.post("/allocate", content=b"not json", headers={"Content-Type": "application/json"})
    assert response.status_code == 401


def test_probes_and_docs_stay_open(guarded):
    for path in ("/healthz", "/readyz", "/docs", "/redoc", "/openapi.json"):
        assert guarded.get(path).status_code == 200, path
    assert guarded.head("/healthz").status_code == guarded.head("/readyz").status_code == 200


@pytest.mark.parametrize("path", ["/models", "/models/active", "/metrics"])
def test_read_routes_take_either_token_once_tokens_are_set(guarded, path):
    missing = guarded.get(path)
    assert missing.status_code == 401 and missing.json()["error"]["code"] == "unauthorized"
    assert guarded.get(path, headers=bearer("guess")).status_code == 403
    assert guarded.get(path, headers=bearer(API)).status_code == 200
    assert guarded.get(path, headers=bearer(ADMIN)).status_code == 200


def test_read_routes_can_be_made_public(make_client):
    client = make_client(api_token=API, admin_token=ADMIN, public_routes={"metrics"})
    assert client.get("/metrics").status_code == 200
    assert client.get("/models").status_code == 401


def test_with_only_the_admin_token_read_routes_need_it(make_client):
    client = make_client(admin_token=ADMIN)
    assert client.post("/allocate", json=dense_body(3, 2)).status_code == 200
    assert client.get("/models").status_code == 401
    assert client.get("/models", headers=bearer(ADMIN)).status_code == 200


def test_without_tokens_everything_is_open(client):
    assert client.post("/allocate", json=dense_body(3, 2)).status_code == 200
    assert client.post("/models/1/activate").status_code == 200
