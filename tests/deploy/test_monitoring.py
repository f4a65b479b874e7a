"""deploy/monitoring stays true to the service: the Grafana dashboard is importable JSON, the
alert rules and the ServiceMonitor parse, and every series they query is one the service's
metric definitions (service/infra/metrics.py) export."""

from __future__ import annotations

import json
import re
from functools import cache

import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families

from service.infra.metrics import Metrics
from tests.conftest import REPO_ROOT
from tests.deploy.test_manifests import documents, effective_env, main_container, one, workload

MONITORING = REPO_ROOT / "deploy" / "monitoring"
SERIES = re.compile(r"\b((?:lognn|process|python)_\w+)")
SUFFIXES = re.compile(r"_(bucket|count|sum|total|info)$")
DURATION = re.compile(r"^\d+[smhd]$")


def family(name: str) -> str:
    return SUFFIXES.sub("", name)


@cache
def exported() -> frozenset[str]:
    """The families a fresh app's registry exposes: every series the service defines."""
    return frozenset(family(item.name) for item in text_string_to_metric_families(Metrics().render().decode()))


def named_in(expressions: list[str]) -> set[str]:
    return {family(name) for expr in expressions for name in SERIES.findall(expr)}


@cache
def dashboard() -> dict:
    return json.loads((MONITORING / "dashboard.json").read_text())


def dashboard_expressions() -> list[str]:
    return [target["expr"] for panel in dashboard()["panels"] for target in panel["targets"]]


@cache
def rules() -> tuple[dict, ...]:
    document = yaml.safe_load((MONITORING / "alerts.yaml").read_text())
    return tuple(rule for group in document["groups"] for rule in group["rules"])


def test_the_dashboard_is_importable_json_with_unique_panels_on_the_datasource_variable():
    board = dashboard()
    assert board["uid"] and board["title"]
    (variable,) = board["templating"]["list"]
    assert variable["type"] == "datasource" and variable["query"] == "prometheus"
    titles = [panel["title"] for panel in board["panels"]]
    assert len(titles) == len(set(titles)) >= 8
    assert len({panel["id"] for panel in board["panels"]}) == len(titles)
    for panel in board["panels"]:
        assert panel["targets"], panel["title"]
        assert panel["datasource"]["uid"] == f"${{{variable['name']}}}"


def test_the_alert_rules_are_complete_and_uniquely_named():
    names = [rule["alert"] for rule in rules()]
    assert len(names) == len(set(names)) >= 6
    for rule in rules():
        assert rule["labels"]["severity"] in {"critical", "warning", "info"}, rule["alert"]
        assert rule["annotations"]["summary"] and rule["annotations"]["description"], rule["alert"]
        assert DURATION.match(rule.get("for", "0s")), rule["alert"]
        assert rule["expr"].count("(") == rule["expr"].count(")"), rule["alert"]


def test_there_is_an_alert_for_no_ready_pod_and_for_overload():
    expressions = {rule["alert"]: rule["expr"] for rule in rules()}
    assert any("absent(lognn_ready)" in expr for expr in expressions.values())
    assert any('code="overloaded"' in expr for expr in expressions.values())


@pytest.mark.parametrize("source", ["dashboard", "alerts"])
def test_every_series_queried_is_one_the_service_exports(source):
    expressions = dashboard_expressions() if source == "dashboard" else [rule["expr"] for rule in rules()]
    used = named_in(expressions)
    assert "lognn_ready" in used
    assert used - exported() == set()


def test_the_series_check_catches_a_misspelt_name():
    assert named_in(["sum(rate(lognn_http_erors_total[5m]))"]) - exported() == {"lognn_http_erors"}


def test_the_service_monitor_scrapes_the_services_port_with_the_pods_api_token():
    (monitor,) = yaml.safe_load_all((MONITORING / "servicemonitor.yaml").read_text())
    service = one("Service")
    assert monitor["spec"]["selector"]["matchLabels"].items() <= service["metadata"]["labels"].items()
    assert monitor["spec"]["selector"]["matchLabels"] == service["spec"]["selector"]
    (endpoint,) = monitor["spec"]["endpoints"]
    assert endpoint["port"] in {port["name"] for port in service["spec"]["ports"]}
    assert endpoint["path"] == "/metrics"
    credentials = endpoint["authorization"]["credentials"]
    (secret,) = documents("secret.example.yaml")
    assert credentials["name"] == secret["metadata"]["name"] and credentials["key"] in secret["stringData"]
    serving = effective_env(main_container(workload("serve"), "serve"))
    assert secret["stringData"][credentials["key"]] == serving["LOGNN_API_TOKEN"]
