"""The dashboard in a real headless Chromium against a live service: a user bakes, watches, reads the
report, downloads, cancels."""

from __future__ import annotations

import json
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from browser_support import IMAGES, start_cornell_bake
from conftest import wait_for_terminal

from lightprobes.volume import read_volume

STATIC = Path(__file__).resolve().parents[1] / "service" / "static"

pytestmark = pytest.mark.browser


def submit_bake(page, scene: Path, preset: str, spacing: float | None = None, cells: str | None = None) -> str:
    page.set_input_files("#scene-file", str(scene))
    if cells is not None:
        page.select_option("#layout-mode", "grid")
        page.fill("#resolution", cells)
    else:
        page.select_option("#layout-mode", "spacing")
        page.fill("#spacing", str(spacing))
    page.select_option("#preset", preset)
    before = set(page.eval_on_selector_all("#bakes tbody tr", "rows => rows.map(r => r.dataset.bake)"))
    page.click("#bake-submit")
    page.wait_for_function("n => document.querySelectorAll('#bakes tbody tr').length > n", arg=len(before))
    ids = page.eval_on_selector_all("#bakes tbody tr", "rows => rows.map(r => r.dataset.bake)")
    (new,) = set(ids) - before
    return new


def open_live(browser, service):
    page = browser.page
    page.goto(service.url + "/")
    page.wait_for_selector("#health:has-text('healthy')")
    page.wait_for_selector("#stream[data-state='live']")
    return page


def test_a_bake_started_over_the_api_appears_and_its_bars_move_live_to_done(live_service, browser, cornell_zip):
    service = live_service()
    page = open_live(browser, service)
    bake = start_cornell_bake(service.url, cornell_zip, resolution=[7, 7, 7], preset="preview")
    row = f"tr[data-bake='{bake['id']}']"
    page.wait_for_selector(row, timeout=5_000)  # from the event stream: the fallback poll is 15 s

    # The page's bars, sampled until the service says the bake is over.
    read_bars = f"""() => [...document.querySelectorAll("{row} .stage")].map(s => [s.dataset.stage,
        parseFloat(s.querySelector('.bar > div').style.width), s.querySelector('.time').textContent])"""
    samples, etas = [], set()
    with httpx.Client(base_url=service.url) as http:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            bars = page.evaluate(read_bars)
            samples.append(tuple(w for _, w, _ in bars))
            etas.update(t for _, _, t in bars if "ETA" in t)
            if http.get(f"/v1/bakes/{bake['id']}").json()["status"] in ("succeeded", "failed", "cancelled"):
                break
            time.sleep(0.1)
        status = wait_for_terminal(http, bake["id"])
    assert status["status"] == "succeeded"
    page.wait_for_selector(f"{row} .status-succeeded", timeout=5_000)
    final = page.evaluate(read_bars)
    assert [name for name, _, _ in final] == [s["name"] for s in status["stages"]]
    assert all(width == 100.0 for _, width, _ in final)
    # Every bar only grows, and the page showed the bake part-way, not just its start and its end.
    for before, after in zip(samples, samples[1:], strict=False):
        assert all(b <= a for b, a in zip(before, after, strict=True)), (before, after)
    totals = {sum(s) for s in samples}
    assert len(totals - {0.0, 400.0}) >= 1, samples
    assert etas, "no stage showed an ETA while it ran"
    # Finished stages show their wall time, e.g. "1.2 s" or "350 ms".
    for _, _, text in final:
        assert text.endswith((" s", " ms")) and "ETA" not in text, text
    browser.assert_no_console_errors()


def test_the_bake_page_shows_the_report_figures_downloads_and_preset(live_service, browser, cornell_zip):
    service = live_service()
    page = open_live(browser, service)
    bake_id = submit_bake(page, cornell_zip, preset="preview", spacing=0.5)
    with httpx.Client(base_url=service.url) as http:
        assert wait_for_terminal(http, bake_id, timeout=180.0, poll=0.2)["status"] == "succeeded"
        report = http.get(f"/v1/bakes/{bake_id}/report").json()
        volume = read_volume(http.get(f"/v1/bakes/{bake_id}/volume").content)
        manifest = http.get(f"/v1/bakes/{bake_id}/textures").json()
    page.wait_for_selector(f"tr[data-bake='{bake_id}'] .status-succeeded", timeout=5_000)
    page.click(f"tr[data-bake='{bake_id}'] a.open")
    page.wait_for_selector("#fig-error svg")

    # probe counts by flag, as the report has them
    for flag in ("valid", "relocated", "inside", "invalid"):
        shown = page.text_content(f"#fig-flags g[data-flag='{flag}'] .value")
        assert int(shown) == report["probes"][flag]
    # the histogram holds every valid probe's error estimate, binned as numpy bins the file's values
    counts = [int(c) for c in page.get_attribute("#fig-error svg", "data-counts").split(",")]
    top = float(page.get_attribute("#fig-error svg", "data-max"))
    valid = np.asarray(volume.probe_error)[(np.asarray(volume.probe_flags) & 1) != 0].astype(np.float64)
    expected, _ = np.histogram(valid, bins=len(counts), range=(0, top))
    assert counts == expected.tolist()
    assert sum(counts) == report["probes"]["valid"]
    # rays traced and time per stage
    assert int(page.get_attribute("#rays", "data-rays")) == report["rays_traced"]
    assert {r.get_attribute("data-stage") for r in page.locator("#fig-time svg rect[data-stage]").all()} == \
        set(report["stage_seconds"])
    assert json.loads(page.text_content("#report-body")) == report
    # the preset's point is ringed on the speed/accuracy figure, as README's table measures it
    assert page.get_attribute("#fig-preset g.current", "data-preset") == "preview"
    presets = json.loads((STATIC / "presets.json").read_text())["presets"]
    preview = next(p for p in presets if p["name"] == "preview")
    assert f"{100 * preview['error']:.1f}% error" in page.text_content("#fig-preset")

    # every download link serves what the API serves
    links = page.eval_on_selector_all("#page-downloads a", "as => as.map(a => [a.getAttribute('href'), a.download])")
    hrefs = {href for href, _ in links}
    textures = {f"/v1/bakes/{bake_id}/textures/{t['name']}" for t in manifest["textures"]}
    assert {f"/v1/bakes/{bake_id}/volume", f"/v1/bakes/{bake_id}/shader"} | textures <= hrefs
    with httpx.Client(base_url=service.url) as http:
        for href, filename in links:
            fetched = page.evaluate("async h => { const r = await fetch(h); return [r.status, (await r.arrayBuffer()).byteLength] }", href)
            direct = http.get(href)
            assert fetched == [200, len(direct.content)] and filename, href
    page.wait_for_selector("#viewer-controls:not([hidden])", timeout=60_000)
    page.wait_for_timeout(500)
    IMAGES.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(IMAGES / "dashboard.png"), full_page=True)
    browser.assert_no_console_errors()


def test_a_bake_started_from_the_page_with_a_grid_of_cells_has_that_many_probes(live_service, browser, cornell_zip):
    service = live_service()
    page = open_live(browser, service)
    bake_id = submit_bake(page, cornell_zip, preset="preview", cells="2, 3, 4")
    with httpx.Client(base_url=service.url) as http:
        layout = http.get(f"/v1/bakes/{bake_id}").json()["layout"]
        assert http.get(f"/v1/layouts/{layout}").json()["probe_count"] == 3 * 4 * 5
    page.fill("#resolution", "2, 0")
    page.set_input_files("#scene-file", str(cornell_zip))
    page.click("#bake-submit")
    page.wait_for_selector("#form-error:has-text('cells')")
    browser.assert_no_console_errors()


def test_cancel_in_the_page_stops_a_running_bake(live_service, browser, cornell_zip):
    service = live_service()
    page = open_live(browser, service)
    bake_id = submit_bake(page, cornell_zip, preset="production", spacing=0.2)
    page.click(f"tr[data-bake='{bake_id}'] a.open")
    page.wait_for_selector("#page-status.status-running", timeout=60_000)
    page.click("#page-cancel")
    page.wait_for_selector(f"tr[data-bake='{bake_id}'] .status-cancelled", timeout=60_000)
    assert httpx.get(f"{service.url}/v1/bakes/{bake_id}").json()["status"] == "cancelled"
    assert page.locator(f"tr[data-bake='{bake_id}'] button.cancel").count() == 0
    assert page.locator("#page-cancel").is_hidden()
    browser.assert_no_console_errors()


def test_with_tokens_the_page_shows_only_its_tenants_bakes(live_service, browser, cornell_zip):
    service = live_service(PROBEBAKE_TOKENS="alice:tok-a,bob:tok-b")
    page = browser.page
    page.goto(service.url + "/")
    page.fill("#token", "tok-a")
    page.dispatch_event("#token", "change")
    page.wait_for_selector("#stream[data-state='live']")
    alice_bake = submit_bake(page, cornell_zip, preset="preview", spacing=1.0)

    page.fill("#token", "tok-b")
    page.dispatch_event("#token", "change")
    page.wait_for_selector("#stream[data-state='live']")
    page.wait_for_timeout(1000)
    assert page.locator(f"tr[data-bake='{alice_bake}']").count() == 0
    assert page.locator("#empty").is_visible()

    page.fill("#token", "")
    page.dispatch_event("#token", "change")
    page.wait_for_selector("#form-error:has-text('401')", timeout=10_000)
