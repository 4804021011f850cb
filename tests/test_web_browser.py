"""The web page in a real browser: headless Chromium (Debian's ``chromium`` and
``chromium-driver``) driven by Selenium against ``wocfd serve --sim``.

It loads every page, is refused without the token, signs in, starts a calibration from the
page and sees the progress change and the result appear, runs a VERIFY from the page (and a
second CAL and VERIFY through the command port) and sees the drift plot, and sees the live
camera and an audit image render (not blank). The screenshots it takes are
the ones in docs/img/: ``WOCFD_SCREENSHOTS=docs/img`` writes them there.

``.ci/run`` installs Chromium when it is missing; where it cannot be installed these tests skip
and say so.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import pytest

from daemonproc import DaemonProcess

TOKEN = "browser-token-0123456789"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver") or (
    "/usr/bin/chromedriver" if os.path.exists("/usr/bin/chromedriver") else None)

webdriver = pytest.importorskip("selenium.webdriver",
                                reason="SELENIUM MISSING: pip install -e '.[test]'")
if not (CHROMIUM and CHROMEDRIVER):
    pytest.skip("BROWSER TESTS SKIPPED: Chromium or its driver is not installed "
                "(apt-get install chromium chromium-driver; .ci/run does this)",
                allow_module_level=True)

from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

#: a pixel-value spread below this means the image is blank
NOT_BLANK = 5.0


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("browser")
    daemon = DaemonProcess(workdir, "--sim", "--state-dir", str(workdir / "state"),
                           "--web-token", TOKEN).start()
    try:
        yield daemon
    finally:
        assert daemon.stop() == 0


@pytest.fixture(scope="module")
def browser():
    os.environ.setdefault("SE_AVOID_STATS", "true")
    profile = tempfile.mkdtemp(prefix="wocfd-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage",
                f"--user-data-dir={profile}", "--window-size=1280,900",
                "--force-device-scale-factor=1"):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    target = os.environ.get("WOCFD_SCREENSHOTS")
    return Path(target) if target else tmp_path_factory.mktemp("screenshots")


def url(cell, path: str) -> str:
    return f"http://127.0.0.1:{cell.web_port}{path}"


def wait(browser, predicate, timeout: float = 60.0, what: str = ""):
    return WebDriverWait(browser, timeout, poll_frequency=0.1).until(
        lambda d: predicate(d), message=what)


def open_page(browser, cell, path: str) -> None:
    browser.get(url(cell, path))
    wait(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "main[data-ready]"),
         what=f"{path} did not finish loading")


def image_spread(browser, element) -> float:
    """Standard deviation of the grey values of a rendered <img> (0 for a blank one)."""
    return browser.execute_script("""
        const img = arguments[0];
        if (!img.complete || !img.naturalWidth) return -1;
        const c = document.createElement('canvas');
        c.width = Math.min(img.naturalWidth, 320); c.height = Math.min(img.naturalHeight, 240);
        const g = c.getContext('2d'); g.drawImage(img, 0, 0, c.width, c.height);
        const d = g.getImageData(0, 0, c.width, c.height).data;
        let s = 0, s2 = 0, n = d.length / 4;
        for (let i = 0; i < d.length; i += 4) { const v = d[i + 1]; s += v; s2 += v * v; }
        return Math.sqrt(Math.max(0, s2 / n - (s / n) ** 2));""", element)


def screenshot(browser, shots: Path, name: str) -> None:
    import cv2
    import numpy as np

    png = browser.get_screenshot_as_png()
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    small = cv2.resize(image, None, fx=0.75, fy=0.75, interpolation=cv2.INTER_AREA)
    shots.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(shots / f"web-{name}.png"), small, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def no_script_errors(browser) -> None:
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"
              and "favicon" not in e["message"] and "401" not in e["message"]]
    assert not errors, errors


def test_every_page_loads(browser, cell):
    for path in ("/status", "/camera", "/work-objects", "/runs"):
        open_page(browser, cell, path)
        assert browser.find_element(By.CSS_SELECTOR, "nav a.current").get_attribute(
            "data-page") == path[1:]
    no_script_errors(browser)


def test_the_live_camera_shows_the_cusp(browser, cell, shots):
    open_page(browser, cell, "/camera")
    live = browser.find_element(By.ID, "live")
    wait(browser, lambda d: "px" in d.find_element(By.ID, "cusp").text,
         what="no cusp on the live view")
    seqs = set()
    deadline = time.monotonic() + 30.0
    while len(seqs) < 4 and time.monotonic() < deadline:
        seqs.add(live.get_attribute("src"))
        time.sleep(0.05)
    assert len(seqs) >= 4  # the view keeps refreshing
    assert image_spread(browser, live) > NOT_BLANK
    assert float(browser.find_element(By.ID, "focus").text) > 0.0
    time.sleep(1.5)  # a settled frames-per-second figure for the picture
    screenshot(browser, shots, "camera")
    no_script_errors(browser)


def test_actions_are_refused_without_the_token(browser, cell):
    open_page(browser, cell, "/status")
    wait(browser, lambda d: d.find_element(By.ID, "state").text.startswith("IDLE"),
         what="the cell never became IDLE")
    assert not browser.find_element(By.ID, "btn-cal").is_enabled()
    status = browser.execute_async_script("""
        const done = arguments[arguments.length - 1];
        fetch('/api/v1/work-objects/1/calibrate', {method: 'POST', body: '{}',
              headers: {'Content-Type': 'application/json'}}).then(r => done(r.status));""")
    assert status == 401
    browser.find_element(By.ID, "token").send_keys("not-the-token-000")
    browser.find_element(By.ID, "signin-button").click()
    wait(browser, lambda d: "refused" in d.find_element(By.ID, "message").text)
    assert not browser.find_element(By.ID, "btn-cal").is_enabled()
    assert cell.ask("STATUS") == "OK,STATUS,IDLE"


def test_a_calibration_started_from_the_page(browser, cell, shots):
    open_page(browser, cell, "/status")
    browser.find_element(By.ID, "token").send_keys(TOKEN)
    browser.find_element(By.ID, "signin-button").click()
    wait(browser, lambda d: d.find_element(By.ID, "btn-cal").is_enabled(),
         what="signing in did not enable the actions")
    browser.find_element(By.ID, "btn-cal").click()
    wait(browser, lambda d: d.find_element(By.ID, "state").text.startswith("BUSY CAL"),
         what="the page never showed the run")
    seen_percent, seen_steps = set(), set()

    def progressing(d):
        seen_percent.add(d.find_element(By.ID, "percent").text)
        current = d.find_elements(By.CSS_SELECTOR, "#diagram g[data-current]")
        if current:
            seen_steps.add(current[0].get_attribute("data-state"))
        if "POINTS" in seen_steps and "shot" not in seen_steps:
            seen_steps.add("shot")
            step = d.find_element(By.ID, "step-image")
            if step.get_attribute("src"):
                screenshot(browser, shots, "status")
        return d.find_element(By.ID, "state").text.startswith("DONE")

    wait(browser, progressing, timeout=180, what="the calibration never finished")
    assert len(seen_percent) >= 3, seen_percent          # the progress changed
    assert {"CAMERA_ORIENTATION", "POINTS"} <= seen_steps, seen_steps
    highlighted = browser.find_element(By.CSS_SELECTOR, "#diagram g[data-current]")
    assert highlighted.get_attribute("data-state") == "DONE"
    if "shot" not in seen_steps or not (shots / "web-status.png").exists():
        screenshot(browser, shots, "status")
    assert cell.ask("STATUS") == "OK,STATUS,DONE,CAL,1"
    result = cell.ask("RESULT,1").split(",")
    open_page(browser, cell, "/work-objects")
    row = browser.find_element(By.ID, "wobj-table").text
    assert f"{result[3]}, {result[4]}, {result[5]}" in row        # the result appeared


def test_verify_from_the_page_draws_the_drift_plot(browser, cell, shots):
    open_page(browser, cell, "/status")
    wait(browser, lambda d: d.find_element(By.ID, "btn-verify").is_enabled())
    browser.find_element(By.ID, "btn-verify").click()
    wait(browser, lambda d: "VERIFY" in d.find_element(By.ID, "state").text and
         d.find_element(By.ID, "state").text.startswith("DONE"), timeout=180,
         what="the VERIFY never finished")
    open_page(browser, cell, "/work-objects/1")
    points = browser.find_elements(By.CSS_SELECTOR, "#drift-plot .point")
    assert len(points) == 1 and points[0].tag_name == "rect"
    # a second CAL (points only) and VERIFY through the command port: three points on the plot
    assert cell.ask("CALW,1,300") == "OK,CALW,1"
    assert cell.ask("VERIFY,1").startswith("OK,VERIFY,1,PASS")
    open_page(browser, cell, "/work-objects/1")
    plot = browser.find_element(By.ID, "drift-plot")
    points = plot.find_elements(By.CSS_SELECTOR, ".point")
    assert sorted(p.tag_name for p in points) == ["circle", "rect", "rect"]
    assert plot.size["width"] > 300 and plot.size["height"] > 100
    assert "mm" in browser.find_element(By.ID, "current-frame").text
    history = browser.find_element(By.ID, "history").text  # how each frame was measured
    assert "points only" in history and "full" in history, history
    screenshot(browser, shots, "work-object")


def test_the_runs_show_each_image_raw_and_annotated(browser, cell, shots):
    open_page(browser, cell, "/runs")
    screenshot(browser, shots, "runs")
    links = browser.find_elements(By.CSS_SELECTOR, "#runs-table a")
    assert len(links) == 4
    links[-1].click()  # the first CAL, with every step
    wait(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "main[data-ready]"))
    assert browser.find_element(By.ID, "run-outcome").text == "DONE"
    pair = browser.find_elements(By.CSS_SELECTOR, ".run-image")[0]
    raw = pair.find_element(By.CSS_SELECTOR, "img.raw")
    annotated = pair.find_element(By.CSS_SELECTOR, "img.annotated")
    wait(browser, lambda d: image_spread(d, raw) >= 0 and image_spread(d, annotated) >= 0,
         what="the audit images did not load")
    assert image_spread(browser, raw) > NOT_BLANK
    assert image_spread(browser, annotated) > NOT_BLANK
    screenshot(browser, shots, "run")
    no_script_errors(browser)
