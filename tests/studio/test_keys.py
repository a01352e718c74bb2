"""The Studio against a server with API keys (real Chromium): the page and its assets load without
a key, every API call answers 401 until a key is entered, the 401 is shown by the key field, and
with the key every API call carries `Authorization: Bearer` (downloads included) while the key
stays in the tab's sessionStorage and out of every URL."""

from __future__ import annotations

import pytest

from conftest import SCREENSHOTS, GuardedPage
from gltf_validator import assert_valid
from live_server import LiveServer

pytestmark = pytest.mark.slow

KEY = "studio-key-0123456789"
DESKTOP = {"viewport": {"width": 1280, "height": 720}}
API_PREFIXES = ("/model", "/bodies", "/clips", "/jobs", "/animations")
REFUSED_LOAD = "status of 401"  # Chromium's console line for each refused fetch


@pytest.fixture(scope="module")
def keyed(small_model_dir, tmp_path_factory):
    base = tmp_path_factory.mktemp("studio-keys")
    env = {"BODIES_DATA": str(base / "data"), "BODIES_API_KEYS": KEY}
    with LiveServer(small_model_dir, base / "server.log", env=env) as srv:
        yield srv


class KeyedPage(GuardedPage):
    """A guarded page that also keeps each API request (to read its headers) and each status."""

    def __init__(self, browser, url: str, **context):
        super().__init__(browser, url, **context)
        self.api_requests: list = []
        self.statuses: dict[str, int] = {}
        self.page.on("response", lambda r: self.statuses.setdefault(r.url.removeprefix(url), r.status))

    def _request(self, request) -> None:
        super()._request(request)
        if request.url.removeprefix(self.url).startswith(API_PREFIXES):
            self.api_requests.append(request)

    def status_text(self) -> str:
        return self.page.locator("#status").inner_text()

    def enter_key(self, key: str) -> None:
        self.page.fill("#api-key", key)
        self.page.click("#key-use")

    def unexpected_errors(self) -> list[str]:
        return [e for e in self.errors if REFUSED_LOAD not in e]


@pytest.fixture
def keyed_page(chromium, keyed):
    pages: list[KeyedPage] = []

    def make() -> KeyedPage:
        pages.append(KeyedPage(chromium, keyed.url, **DESKTOP))
        return pages[-1]

    yield make
    for p in pages:
        p.close()


def test_without_a_key_the_page_loads_and_says_it_needs_one(keyed_page, keyed):
    assert keyed.client.get("/model").status_code == 401
    g = keyed_page()
    g.page.goto(keyed.url + "/studio")
    g.page.wait_for_function("document.getElementById('key-form').classList.contains('needs-key')")
    assert "needs an API key (401)" in g.status_text()
    assert g.page.evaluate("document.activeElement.id") == "api-key"
    assert all(s == 200 for u, s in g.statuses.items() if u.startswith("/studio")), g.statuses  # public assets
    assert g.statuses["/model"] == 401 and g.page.locator("#measurements .row").count() == 0
    g.page.screenshot(path=SCREENSHOTS / "studio-needs-key.png")
    g.enter_key("not-the-key")
    g.page.wait_for_function("document.getElementById('status').textContent.includes('refused')")
    assert "API key refused (401)" in g.status_text() and not g.page.evaluate("window.studio.ready")
    assert g.unexpected_errors() == [] and g.outside == []


def test_with_the_key_every_call_carries_it_and_it_stays_out_of_urls(keyed_page, keyed, tmp_path):
    g = keyed_page()
    g.page.goto(keyed.url + "/studio")
    g.page.wait_for_function("document.getElementById('key-form').classList.contains('needs-key')")
    before = len(g.api_requests)
    g.enter_key(KEY)
    g.page.wait_for_function("window.studio && window.studio.ready", timeout=60_000)
    assert not g.page.locator("#key-form").get_attribute("class")
    assert g.page.evaluate(f"sessionStorage.getItem('semantic-bodies.api-key') === {KEY!r}")
    assert g.page.evaluate("localStorage.length") == 0 and g.context.cookies() == []
    g.page.locator("#glb-links a[data-rig]").first.wait_for()
    with g.page.expect_download() as download:  # a link cannot send the header: fetched, saved from a blob
        g.page.locator("#glb-links a[data-rig]").first.click()
    assert_valid(open(download.value.path(), "rb").read())
    g.page.select_option("#clip", "walk")
    g.page.wait_for_function("document.getElementById('view').dataset.animation", timeout=60_000)
    with g.page.expect_download() as download:
        g.page.click("#anim-link")
    assert_valid(open(download.value.path(), "rb").read())
    g.page.reload()  # the same tab keeps its key
    g.page.wait_for_function("window.studio && window.studio.ready", timeout=60_000)
    sent = g.api_requests[before:]
    assert len(sent) >= 6
    for request in sent:
        assert request.all_headers().get("authorization") == f"Bearer {KEY}", request.url
    assert all(KEY not in r.url for r in g.api_requests) and KEY not in g.page.url
    assert KEY not in g.page.locator("#share").input_value()
    assert g.unexpected_errors() == [] and g.outside == []


def test_a_new_tab_has_no_key(keyed_page, keyed):
    g = keyed_page()
    g.page.goto(keyed.url + "/studio")
    g.page.wait_for_function("document.getElementById('key-form').classList.contains('needs-key')")
    assert g.page.input_value("#api-key") == ""
