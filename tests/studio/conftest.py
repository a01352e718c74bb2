"""Browser fixtures: the API on a live server, Debian's Chromium driven by Playwright (never a
downloaded browser), and pages whose every request must stay on the server's host."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from live_server import REPO, LiveServer
from service.api.routers.studio import STUDIO_FILES, SWAGGER_FILES, missing_assets

CHROMIUM = os.environ.get("BODIES_CHROMIUM", "/usr/bin/chromium")
SCREENSHOTS = REPO / "build" / "screenshots"
# Software WebGL (the test machines have no GPU), and no name resolves but the loopback address:
# the network is blocked without intercepting requests (interception would add to every latency).
CHROMIUM_ARGS = ["--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--ignore-gpu-blocklist",
                 "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1"]


@pytest.fixture(scope="session")
def chromium():
    """A headless Chromium (skips, saying what to install, when Playwright or Chromium is missing)."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright (the dev extra)")
    if not (Path(CHROMIUM).is_file() or shutil.which(CHROMIUM)):
        pytest.skip(f"no Chromium at {CHROMIUM}: apt-get install -y chromium (`make test` does)")
    missing = missing_assets(STUDIO_FILES + SWAGGER_FILES)
    if missing:
        pytest.fail(f"studio assets not built ({', '.join(missing)}): run `make studio`", pytrace=False)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield browser
        browser.close()


@pytest.fixture(scope="module")
def live(small_model_dir, tmp_path_factory):
    base = tmp_path_factory.mktemp("studio")
    with LiveServer(small_model_dir, base / "server.log", env={"BODIES_DATA": str(base / "data")}) as srv:
        yield srv


class GuardedPage:
    """A page that records console errors, page errors and any request leaving the server's host
    (which fails: the browser resolves no other name)."""

    def __init__(self, browser, url: str, **context):
        self.url = url
        self.context = browser.new_context(accept_downloads=True, **context)
        self.errors: list[str] = []
        self.outside: list[str] = []
        self.page = self.context.new_page()
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on("request", self._request)

    def _request(self, request) -> None:
        if not request.url.startswith((self.url + "/", "data:", "blob:")):
            self.outside.append(request.url)

    def open_studio(self, path: str = "/") -> None:
        self.page.goto(self.url + path)
        self.page.wait_for_function("window.studio && window.studio.ready", timeout=60_000)

    def assert_clean(self) -> None:
        assert self.outside == [] and self.errors == []

    def close(self) -> None:
        self.context.close()


@pytest.fixture
def guarded(chromium, live):
    pages: list[GuardedPage] = []

    def make(**context) -> GuardedPage:
        pages.append(GuardedPage(chromium, live.url, **context))
        return pages[-1]

    yield make
    for p in pages:
        p.close()
