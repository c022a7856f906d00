"""The dashboard in a real headless Chromium against a live service: a user bakes, watches, cancels."""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import httpx
import pytest
from conftest import wait_for_terminal

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture
def browser_page():
    playwright = pytest.importorskip("playwright.sync_api")
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page()
        page.set_default_timeout(60_000)
        yield page
        browser.close()


@pytest.fixture
def cornell_zip(tmp_path: Path) -> Path:
    """The shipped Cornell box as a user uploads an OBJ with its MTL: one zip."""
    src = ROOT / "examples" / "cornell-box"
    out = tmp_path / "cornell-box.zip"
    with zipfile.ZipFile(out, "w") as z:
        for name in ("CornellBox-Original.obj", "CornellBox-Original.mtl"):
            z.write(src / name, name)
    return out


def submit_bake(page, scene: Path, spacing: float, preset: str) -> str:
    page.set_input_files("#scene-file", str(scene))
    page.fill("#spacing", str(spacing))
    page.select_option("#preset", preset)
    page.click("#bake-submit")
    row = page.locator("#bakes tbody tr").first
    row.wait_for()
    return row.get_attribute("data-bake")


def test_a_bake_started_in_the_page_streams_to_succeeded_and_shows_its_report(
        live_service, browser_page, cornell_zip):
    service = live_service()
    page = browser_page
    page.goto(service.url + "/")
    page.wait_for_selector("#health:has-text('healthy')")
    page.wait_for_selector("#stream[data-state='live']")

    bake_id = submit_bake(page, cornell_zip, spacing=1.0, preset="preview")
    row = page.locator(f"tr[data-bake='{bake_id}']")
    with httpx.Client(base_url=service.url) as http:
        status = wait_for_terminal(http, bake_id, timeout=120.0, poll=0.2)
    assert status["status"] == "succeeded"
    # The page learns of it from the event stream: its fallback poll is 15 s, so allow well under that.
    page.wait_for_selector(f"tr[data-bake='{bake_id}'] .status-succeeded", timeout=5_000)
    status = httpx.get(f"{service.url}/v1/bakes/{bake_id}").json()
    shown = {row.locator(".stage").nth(i).get_attribute("data-stage") for i in range(row.locator(".stage").count())}
    assert shown == {s["name"] for s in status["stages"]} >= {"prepare", "irradiance", "depth", "assemble"}
    for stage in status["stages"]:
        text = row.locator(f".stage[data-stage='{stage['name']}'] .muted").inner_text()
        assert text == f"{stage['done']}/{stage['total']}"

    row.locator("button.report").click()
    page.wait_for_selector(f"#report-id:text-is('{bake_id}')")
    report = json.loads(page.inner_text("#report-body"))
    assert report == httpx.get(f"{service.url}/v1/bakes/{bake_id}/report").json()
    assert set(report["stage_seconds"]) >= {"prepare", "irradiance", "depth", "assemble"}


def test_cancel_in_the_page_stops_a_running_bake(live_service, browser_page, cornell_zip):
    service = live_service()
    page = browser_page
    page.goto(service.url + "/")
    page.wait_for_selector("#stream[data-state='live']")

    bake_id = submit_bake(page, cornell_zip, spacing=0.2, preset="production")
    page.wait_for_selector(f"tr[data-bake='{bake_id}'] .status-running", timeout=60_000)
    page.locator(f"tr[data-bake='{bake_id}'] button.cancel").click()
    page.wait_for_selector(f"tr[data-bake='{bake_id}'] .status-cancelled", timeout=60_000)
    assert httpx.get(f"{service.url}/v1/bakes/{bake_id}").json()["status"] == "cancelled"
    assert page.locator(f"tr[data-bake='{bake_id}'] button.cancel").count() == 0


def test_with_tokens_the_page_shows_only_its_tenants_bakes(live_service, browser_page, cornell_zip):
    service = live_service(PROBEBAKE_TOKENS="alice:tok-a,bob:tok-b")
    page = browser_page
    page.goto(service.url + "/")
    page.fill("#token", "tok-a")
    page.dispatch_event("#token", "change")
    page.wait_for_selector("#stream[data-state='live']")
    alice_bake = submit_bake(page, cornell_zip, spacing=1.0, preset="preview")

    page.fill("#token", "tok-b")
    page.dispatch_event("#token", "change")
    page.wait_for_selector("#stream[data-state='live']")
    page.wait_for_timeout(1000)
    assert page.locator(f"tr[data-bake='{alice_bake}']").count() == 0
    assert page.locator("#empty").is_visible()

    page.fill("#token", "")
    page.dispatch_event("#token", "change")
    page.wait_for_selector("#form-error:has-text('401')", timeout=10_000)
