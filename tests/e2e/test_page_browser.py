"""The operator's page as a person sees it: a real server, the page in headless Chromium.

Chromium runs the page's script against the live service; its DOM is read back with
``--dump-dom`` and a screenshot is checked for the drawn cell. Debian's ``chromium`` package
provides the browser (``.ci/run`` installs it); without it the test is skipped, saying so.
"""

import re
import shutil
import subprocess
from html.parser import HTMLParser

import numpy as np
import pytest
from PIL import Image

from tests.conftest import fill_store
from tests.service.api.payloads import dense_body
from tests.service.api.test_page import REJECTION, publish_gated, write_rejected_job

pytestmark = [pytest.mark.live, pytest.mark.slow]

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
USERS, SERVERS = 24, 4
# The page's colour of server 0 (page.js, serverColour): hsl(210, 62%, 46%).
SERVER_ZERO_RGB = (45, 117, 190)


class Elements(HTMLParser):
    """Every start tag with its attributes, and the page's text."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data):
        self.text.append(data)

    def having(self, tag: str, css_class: str) -> list[dict]:
        return [attrs for name, attrs in self.tags if name == tag and css_class in (attrs.get("class") or "").split()]


def chromium(url: str, profile, *flags: str) -> subprocess.CompletedProcess:
    """Headless Chromium on ``url``, the page's script given 20 s of virtual time to finish."""
    command = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",  # the test may run as root (CI containers)
        "--disable-gpu",
        "--hide-scrollbars",
        f"--user-data-dir={profile}",
        "--window-size=1400,1800",
        "--virtual-time-budget=20000",
        *flags,
        url,
    ]
    return subprocess.run(command, capture_output=True, text=True, timeout=180, check=True)


@pytest.fixture
def page_service(tmp_path, start_service):
    """A live service with a fine-tuned version 2, a rejected job and two answered cells."""
    store = fill_store(tmp_path / "model_store")
    publish_gated(store)
    write_rejected_job(store.root)
    service = start_service(store.root)
    with service.client() as http:
        for seed in range(2):
            assert http.post("/allocate", json=dense_body(USERS, SERVERS, seed=seed)).status_code == 200
    return service


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)")
def test_the_page_shows_the_versions_the_jobs_and_a_decision_drawn_on_a_cell(page_service, tmp_path):
    dom = chromium(f"{page_service.url}/", tmp_path / "profile", "--dump-dom").stdout
    page = Elements()
    page.feed(dom)
    text = " ".join(page.text)

    versions = {attrs["data-version"] for attrs in page.having("tr", "version")}
    assert versions == {"1", "2"}, text[:2000]
    assert "2 ← 1" in text and "gate: held-out ×0.950 on 12 cells (accepted)" in text
    assert "serving version 1" in text
    [job] = page.having("tr", "job")
    assert job["data-status"] == "rejected" and REJECTION in text

    assert re.search(r'data-drawn="[1-9]', dom), "the cell explorer drew nothing"
    assert len(page.having("circle", "user")) == USERS
    assert len(page.having("rect", "server")) == SERVERS
    associations = page.having("line", "assoc")
    assert {attrs["data-user"] for attrs in associations} == {f"u{i}" for i in range(USERS)}
    assert len(page.having("tr", "user-row")) == USERS
    assert "mean delay" in text and "lognn" in text

    shot = tmp_path / "page.png"
    chromium(f"{page_service.url}/", tmp_path / "profile", f"--screenshot={shot}")
    pixels = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    near_server_zero = (np.abs(pixels - SERVER_ZERO_RGB).sum(axis=2) < 30).sum()
    assert near_server_zero > 200, "server 0's colour is not on the screenshot"
    assert (pixels.sum(axis=2) < 600).mean() > 0.02, "the screenshot is almost blank"
