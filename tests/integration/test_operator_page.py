"""The operator's page in a real browser (Debian's chromium, headless, driven by selenium through
Debian's chromedriver) during a small simulated fleet: real router, agents and ground station.

The page loads, shows one element per UAV, a clicked person's crop arrives from its drone (a
JPEG under 20 kB), an alert acknowledged on the page is acknowledged in /api/state and in the
ground station's SQLite, and a screenshot is taken. ``.ci/run`` installs chromium and
chromium-driver; elsewhere the test is skipped when they are missing (never under CI).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import urllib.request

import pytest

from ground_station.store import Store
from tests.integration.conftest import FAKE, STATIC_POSE, wait_for

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
UAVS = ("uav-1", "uav-2")


def _browser_or_skip():
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not os.path.exists(p)]
    try:
        from selenium import webdriver  # noqa: F401
    except ImportError:
        missing.append("selenium")
    if missing:
        if os.environ.get("CI"):
            pytest.fail(f"the browser tests need {', '.join(missing)} (.ci/run installs them)")
        pytest.skip(f"no {', '.join(missing)} here (apt-get install chromium chromium-driver; pip install the test extra)")


def start_browser(width: int = 1400, height: int = 900):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", f"--window-size={width},{height}",
                "--autoplay-policy=no-user-gesture-required", "--no-first-run", "--disable-extensions"):
        opts.add_argument(arg)
    return webdriver.Chrome(options=opts, service=Service(CHROMEDRIVER))


def page_url(procs, name: str, timeout_s: float = 60.0) -> str:
    line = wait_for(lambda: re.search(r"operator page at (http://\S+)", procs.log(name)), timeout_s, "the page's URL line")
    return line.group(1)


def get_json(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read())


def test_operator_page_in_a_browser(procs, tmp_path, image_folder):
    _browser_or_skip()
    _, endpoint = procs.router()
    db, stats = tmp_path / "gs.db", tmp_path / "gs-stats.json"
    procs.ground_station(endpoint, db, stats, "--http", "127.0.0.1:0", "--lying-s", "2", "--stale-s", "60")
    for uav in UAVS:
        procs.agent(uav, endpoint, str(image_folder), "--loop", "--source-fps", "8", "--perception-factory", FAKE, *STATIC_POSE)
    url = page_url(procs, "ground-station")
    wait_for(lambda: len(get_json(url + "api/state")["uavs"]) == len(UAVS), 60.0, "both UAVs in /api/state")

    driver = start_browser()
    try:
        from selenium.webdriver.common.by import By

        driver.set_script_timeout(30)
        driver.get(url)
        # the page loads, live, one element per UAV (and one marker each on the map)
        wait_for(lambda: int(driver.find_element(By.TAG_NAME, "body").get_attribute("data-updates") or 0) >= 3, 30.0,
                 "the page to take three live updates")
        assert sorted(e.get_attribute("data-uav") for e in driver.find_elements(By.CSS_SELECTOR, "[data-uav]")) == list(UAVS)
        assert len(driver.find_elements(By.CSS_SELECTOR, "[data-uav-marker]")) == len(UAVS)
        assert driver.find_element(By.ID, "gs-link").get_attribute("data-link") == "ok"
        health = driver.find_element(By.CSS_SELECTOR, '[data-uav="uav-1"] .health').text
        assert "fps" in health and "GPS fix" in health

        # a casualty alert (the fake lying person) appears, highlighted as new, and is acknowledged on the page
        alert = wait_for(lambda: driver.find_elements(By.CSS_SELECTOR, "li.possible_casualty[data-alert]"), 40.0,
                         "a casualty alert on the page")[0]
        alert_id = alert.get_attribute("data-alert")
        assert "new" in alert.get_attribute("class").split()
        alert.find_element(By.CSS_SELECTOR, "button[data-ack]").click()
        wait_for(lambda: any(a["id"] == alert_id and a["acked"] for a in get_json(url + "api/state")["alerts"]), 20.0,
                 "/api/state to say the alert is acknowledged")
        wait_for(lambda: driver.find_element(By.CSS_SELECTOR, f'[data-alert="{alert_id}"]').get_attribute("data-acked") == "true",
                 10.0, "the page to show the acknowledgement")

        # a person's picture on demand: click a person on the map, the crop arrives from its drone
        click = "const el = document.querySelector('path[data-person]'); if (!el) return null; " \
                "el.dispatchEvent(new MouseEvent('click', {bubbles: true})); return el.getAttribute('data-person');"
        wait_for(lambda: driver.execute_script(click), 30.0, "a person on the map to click")
        img = driver.find_element(By.ID, "crop")
        wait_for(lambda: img.get_attribute("data-bytes"), 30.0,
                 f"the crop to arrive ({driver.find_element(By.ID, 'crop-info').text!r})")
        n_bytes = int(img.get_attribute("data-bytes"))
        assert 0 < n_bytes < 20_000
        assert driver.execute_script("return arguments[0].naturalWidth", img) > 0

        shot = tmp_path / "operator_map.png"
        driver.save_screenshot(str(shot))
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        if os.environ.get("OPERATOR_MAP_SCREENSHOT"):  # e.g. docs/operator_map.png
            shutil.copyfile(shot, os.environ["OPERATOR_MAP_SCREENSHOT"])
    finally:
        driver.quit()

    procs.stop_all()
    with Store(db) as store:  # acknowledged in the ground station's history too
        assert alert_id in store.acks()
