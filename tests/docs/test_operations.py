"""docs/OPERATIONS.md stays true: every setting is listed, and the metrics table names exactly
the series the service exposes (deploy/monitoring's dashboard and alerts: tests/deploy)."""

import re

from prometheus_client.parser import text_string_to_metric_families

from service.infra.settings import Settings
from tests.conftest import REPO_ROOT

TEXT = (REPO_ROOT / "docs" / "OPERATIONS.md").read_text()
SUFFIXES = re.compile(r"_(bucket|count|sum|total|info)$")


def family(name: str) -> str:
    return SUFFIXES.sub("", name)


def test_every_setting_is_documented():
    missing = [f"LOGNN_{name.upper()}" for name in Settings.model_fields if f"LOGNN_{name.upper()}" not in TEXT]
    assert missing == []


def test_the_metrics_table_names_the_exposed_series(client):
    exposed = {family(item.name) for item in text_string_to_metric_families(client.get("/metrics").text)}
    table = TEXT[TEXT.index("## Metrics") : TEXT.index("**The quality signal.**")]
    documented = {family(name) for name in re.findall(r"^\| `(lognn_\w+)`", table, re.M)}
    assert documented
    assert documented - exposed == set()
    assert {family(name) for name in exposed if name.startswith("lognn_")} <= documented
