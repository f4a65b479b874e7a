"""The operator's page at / and the JSON routes it adds: recent traffic and the job list."""

import fnmatch
import re
import tomllib

import torch

from service.api.page import STATIC
from service.jobs.records import JobRecord, Progress, Validation, now
from tests.conftest import REPO_ROOT, publish_fresh
from tests.service.api.payloads import dense_body

GATE = {
    "active": 2.0,
    "candidate": 1.9,
    "held_out": 12,
    "change": 0.95,
    "decision": "accepted",
    "reason": "held-out change 0.950 is below 0.990 and no reference family is worse beyond 1.020",
    "reference": {"paper": {"active": 2.0, "candidate": 2.01, "change": 1.005}},
}
REJECTION = "held-out change 1.030 is not below the margin 0.990"


def publish_gated(store) -> str:
    """A fine-tuned version 2 of version 1, with the gate's figures in its metrics (not active)."""
    torch.manual_seed(3)
    return publish_fresh(
        store, parent="1", training_data={"source": "test fine-tune"}, metrics={"gate": GATE}, activate=False
    )


def write_rejected_job(store_root) -> JobRecord:
    """A finished, rejected job's record where the service finds its jobs at start-up."""
    record = JobRecord(
        job_id="0123456789abcdef",
        status="rejected",
        progress=Progress(step=20, total=20),
        loss=[1.0, 0.9],
        validation=Validation(
            active=1.0, candidate=1.03, held_out=8, change=1.03, decision="rejected", reason=REJECTION
        ),
        base_version="1",
        data={"from_body": 0, "from_recent_traffic": 32, "train": 24, "held_out": 8},
        started_at=now(),
        finished_at=now(),
    )
    jobs = store_root / "jobs"
    jobs.mkdir(parents=True, exist_ok=True)
    (jobs / f"{record.job_id}.json").write_text(record.model_dump_json())
    return record


def test_the_page_is_served_with_its_own_files_only(client):
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "default-src 'self'" in page.headers["content-security-policy"]
    assert "http" not in page.text
    assets = re.findall(r'(?:src|href)="([^"]+)"', page.text)
    assert sorted(assets) == ["page-assets/page.css", "page-assets/page.js"]
    for asset in assets:
        assert client.get(f"/{asset}").status_code == 200
    script = client.get("/page-assets/page.js").text
    # The SVG namespace is a name, not a request; the script calls only paths relative to the
    # page, so it works behind a path prefix too.
    assert re.findall(r"https?://[^\s\"']+", script) == ["http://www.w3.org/2000/svg"]
    called = re.findall(r'call\(`?"?([^"`?]+)', script)
    assert "allocate" in called and not [path for path in called if path.startswith("/")]


def test_recent_traffic_gives_back_cells_that_allocate_answers_the_same(client):
    first, second = dense_body(5, 2, seed=1), dense_body(7, 3, seed=2)
    answers = [client.post("/allocate", json=body).json() for body in (first, second)]
    recent = client.get("/traffic/recent", params={"limit": 5}).json()
    assert recent["left_out"] == 0
    assert [len(cell["users"]) for cell in recent["cells"]] == [7, 5]
    newest = recent["cells"][0]
    assert [user["id"] for user in newest["users"]] == [f"u{i}" for i in range(7)]
    assert all("local_cpu" not in user for user in newest["users"])
    small = client.get("/traffic/recent", params={"limit": 5, "max_links": 10}).json()
    assert [len(cell["users"]) for cell in small["cells"]] == [5] and small["left_out"] == 1
    again = client.post("/allocate", json=newest).json()
    assert again["predicted_delay"]["mean"] == answers[1]["predicted_delay"]["mean"]


def test_recent_traffic_is_guarded_like_the_other_read_routes(make_client):
    client = make_client(api_token="api-secret", admin_token="admin-secret")
    assert client.get("/traffic/recent").status_code == 401
    assert client.get("/traffic/recent", headers={"Authorization": "Bearer admin-secret"}).status_code == 200
    assert make_client(api_token="api-secret", public_routes=["traffic"]).get("/traffic/recent").status_code == 200


def test_the_job_list_shows_the_newest_jobs_with_the_gates_reason(model_store_copy, make_client):
    record = write_rejected_job(model_store_copy.root)
    client = make_client()
    jobs = client.get("/finetune").json()["jobs"]
    assert [job["job_id"] for job in jobs] == [record.job_id]
    assert jobs[0]["status"] == "rejected" and jobs[0]["validation"]["reason"] == REJECTION
    guarded = make_client(admin_token="admin-secret")
    assert guarded.get("/finetune").status_code == 401


def test_the_page_files_are_package_data():
    patterns = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"][
        "service"
    ]
    files = [path.name for path in STATIC.iterdir()]
    assert {"index.html", "page.js", "page.css"} <= set(files)
    assert all(any(fnmatch.fnmatch(f"api/static/{name}", pattern) for pattern in patterns) for name in files)
