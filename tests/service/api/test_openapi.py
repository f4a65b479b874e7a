"""The OpenAPI document: valid, described, generator-friendly, and served with offline docs pages."""

import jsonschema
import pytest
from openapi_spec_validator import validate

from tests.service.api.payloads import dense_body, sparse_from_dense

PROTECTED = {
    ("post", "/allocate"): [{"apiToken": []}],
    ("post", "/allocate/batch"): [{"apiToken": []}],
    ("post", "/finetune"): [{"adminToken": []}],
    ("get", "/finetune"): [{"adminToken": []}],
    ("get", "/finetune/{job_id}"): [{"adminToken": []}],
    ("delete", "/finetune/{job_id}"): [{"adminToken": []}],
    ("post", "/models/{version}/activate"): [{"adminToken": []}],
    ("get", "/models"): [{"apiToken": []}, {"adminToken": []}],
    ("get", "/models/active"): [{"apiToken": []}, {"adminToken": []}],
    ("get", "/metrics"): [{"apiToken": []}, {"adminToken": []}],
    ("get", "/traffic/recent"): [{"apiToken": []}, {"adminToken": []}],
}


@pytest.fixture(scope="module")
def schema(module_client) -> dict:
    return module_client.get("/openapi.json").json()


def operations(schema: dict):
    for path, methods in schema["paths"].items():
        for method, operation in methods.items():
            yield method, path, operation


def test_the_schema_is_valid_openapi(schema):
    validate(schema)


def test_every_schema_and_field_has_a_description(schema):
    missing = [
        f"{name}.{field}" if field else name
        for name, component in schema["components"]["schemas"].items()
        for field, spec in [(None, component), *component.get("properties", {}).items()]
        if not spec.get("description")
    ]
    assert missing == []


@pytest.mark.parametrize(
    "model, field, unit",
    [
        ("UserIn", "task_size", "bits"),
        ("UserIn", "local_cpu", "cycles/s"),
        ("ServerIn", "cpu", "cycles/s"),
        ("LinkIn", "gain", "linear"),
        ("ParamsIn", "bandwidth", "Hz"),
        ("ParamsIn", "noise_power", "W"),
        ("ParamsIn", "p_max", "W"),
        ("DenseCell", "time_budget_ms", "ms"),
        ("SparseCell", "links", "sparse"),
        ("AllocationOut", "power", "W"),
        ("AllocationOut", "cpu", "cycles/s"),
        ("UserDelayOut", "delay", " s"),
        ("DelaySummary", "mean", " s"),
        ("AllocateResponse", "inference_ms", "ms"),
    ],
)
def test_quantities_state_their_unit(schema, model, field, unit):
    assert unit in schema["components"]["schemas"][model]["properties"][field]["description"]


def test_the_two_link_forms_are_one_of_two_whole_schemas(schema):
    components = schema["components"]["schemas"]
    assert components["AllocateRequest"]["oneOf"] == [
        {"$ref": "#/components/schemas/DenseCell"},
        {"$ref": "#/components/schemas/SparseCell"},
    ]
    assert (
        "channel_gains" in components["DenseCell"]["required"] and "links" not in components["DenseCell"]["properties"]
    )
    assert (
        "links" in components["SparseCell"]["required"]
        and "channel_gains" not in components["SparseCell"]["properties"]
    )
    assert components["BatchRequest"]["properties"]["cells"]["items"] == {
        "$ref": "#/components/schemas/AllocateRequest"
    }


def test_a_body_validates_against_the_schema_as_the_service_decides(schema):
    document = {"$ref": "#/components/schemas/AllocateRequest", "components": schema["components"]}
    validator = jsonschema.Draft202012Validator(document)
    dense = dense_body(3, 2)
    sparse = sparse_from_dense(dense)
    both = {**dense, "links": sparse["links"]}
    neither = {key: value for key, value in dense.items() if key != "channel_gains"}
    assert validator.is_valid(dense) and validator.is_valid(sparse)
    assert not validator.is_valid(both) and not validator.is_valid(neither)
    assert not validator.is_valid({**dense, "colour": "red"})


def test_protected_routes_declare_their_bearer_scheme(schema):
    schemes = schema["components"]["securitySchemes"]
    assert schemes["apiToken"] == {**schemes["apiToken"], "type": "http", "scheme": "bearer"}
    assert schemes["adminToken"]["scheme"] == "bearer"
    for method, path, operation in operations(schema):
        assert operation.get("security") == PROTECTED.get((method, path)), (method, path)


def test_operation_ids_are_stable_and_readable(schema):
    ids = {(method, path): operation["operationId"] for method, path, operation in operations(schema)}
    assert len(set(ids.values())) == len(ids)
    assert ids[("post", "/allocate")] == "allocate"
    assert ids[("post", "/allocate/batch")] == "allocateBatch"
    assert ids[("get", "/models")] == "listModels"
    assert all("_" not in operation_id for operation_id in ids.values())


def test_error_answers_use_the_error_body(schema):
    assert "HTTPValidationError" not in schema["components"]["schemas"]
    for method, path, operation in operations(schema):
        for status, answer in operation["responses"].items():
            if status.startswith(("4", "5")):
                body = answer["content"]["application/json"]["schema"]
                assert body == {"$ref": "#/components/schemas/ErrorResponse"}, (method, path, status)


@pytest.mark.parametrize("page, asset", [("/docs", "swagger-ui-bundle.js"), ("/redoc", "redoc.standalone.js")])
def test_docs_pages_load_their_assets_from_the_service(client, page, asset):
    html = client.get(page).text
    assert f"/docs-assets/{asset}" in html
    assert "http://" not in html and "https://" not in html
    script = client.get(f"/docs-assets/{asset}")
    assert script.status_code == 200 and len(script.content) > 100_000
    assert client.get("/docs-assets/swagger-ui.css").status_code == 200


def test_allocate_declares_the_internal_error_and_the_dead_solver_answers(schema):
    answers = schema["paths"]["/allocate"]["post"]["responses"]
    assert {"500", "503"} <= set(answers)
    assert "solver process died" in answers["503"]["description"]


def test_every_answer_declares_its_request_id_and_model_version_and_overload_its_retry_after(schema):
    headers = schema["components"]["headers"]
    assert headers["Retry-After"]["schema"] == {"type": "integer", "minimum": 1}
    for method, path, operation in operations(schema):
        for status, answer in operation["responses"].items():
            declared = {name for name, ref in answer["headers"].items() if ref["$ref"].endswith(f"/{name}")}
            expected = {"X-Request-ID", "X-Model-Version"} | ({"Retry-After"} if status in ("429", "503") else set())
            assert declared == expected, (method, path, status)


def test_the_error_code_is_an_enum_of_the_codes_the_service_answers_with(schema):
    from service.api.errors import ERROR_ANSWERS, STATUS_CODES

    codes = set(schema["components"]["schemas"]["ErrorBody"]["properties"]["code"]["enum"])
    assert set(STATUS_CODES.values()) <= codes
    assert {answer.code for answer in ERROR_ANSWERS.values() if answer.code} <= codes
    assert {"model_version_not_found", "numerically_out_of_range", "unanswerable"} <= codes


def test_metrics_declare_a_text_schema(schema):
    content = schema["paths"]["/metrics"]["get"]["responses"]["200"]["content"]["text/plain"]
    assert content["schema"] == {"type": "string"} and "# TYPE" in content["example"]


def test_the_documented_version_is_the_package_version(schema):
    from importlib import metadata

    assert schema["info"]["version"] == metadata.version("lognn-service")


IMPLEMENTATION_WORDS = ("TypedDict", "pydantic", "orjson", "faster", "tensor", "torch")


def test_descriptions_are_written_for_users_not_about_the_implementation(schema):
    def descriptions(node):
        if isinstance(node, dict):
            for key, value in node.items():
                if key == "description" and isinstance(value, str):
                    yield value
                else:
                    yield from descriptions(value)
        elif isinstance(node, list):
            for item in node:
                yield from descriptions(item)

    leaks = [text for text in descriptions(schema) for word in IMPLEMENTATION_WORDS if word.lower() in text.lower()]
    assert leaks == []
