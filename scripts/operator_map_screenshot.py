"""A screenshot of the operator's page during the fleet demo (docs/operator_map.png).

    python scripts/operator_map_screenshot.py [--out docs/operator_map.png] [--at 48] [--drones 3] [--fake]

Runs ``fleet-sim`` (the shipped model unless ``--fake``; the shared world with its scripted
events), opens the page in Debian's chromium (headless, selenium + chromedriver), waits until
``--at`` seconds into the run, clicks the person of the newest casualty alert (or any person) so
its crop shows, and saves the page. Needs chromium and chromium-driver (apt) and selenium (the
project's test extra).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# click person arguments[0] on the map (or any person): one step in the page, so no marker goes stale between
CLICK_PERSON = """
const els = [...document.querySelectorAll('path[data-person]')];
const el = els.find((e) => e.getAttribute('data-person') === arguments[0]) || els[0];
if (!el) return null;
el.dispatchEvent(new MouseEvent('click', {bubbles: true}));
el.dispatchEvent(new MouseEvent('mouseover', {bubbles: true}));
return el.getAttribute('data-person');
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "operator_map.png")
    ap.add_argument("--at", type=float, default=48.0, help="seconds into the run")
    ap.add_argument("--drones", type=int, default=3)
    ap.add_argument("--fake", action="store_true", help="the model-free fake perception")
    args = ap.parse_args()

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By

    out_dir = Path(tempfile.mkdtemp(prefix="operator-map-"))
    cmd = [sys.executable, "-m", "ground_station.fleet_sim", "--drones", str(args.drones), "--duration", str(args.at + 60),
           "--out", str(out_dir)]
    if args.fake:
        cmd += ["--perception-factory", "tests.doubles:FakePerception"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    sim = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           start_new_session=True)
    driver = None
    try:
        url, t0 = None, None
        deadline = time.monotonic() + 300
        while url is None or t0 is None:
            line = sim.stdout.readline()
            if not line or time.monotonic() > deadline:
                print(f"fleet-sim ended or hung before its page came up; logs in {out_dir}", file=sys.stderr)
                return 1
            print(line, end="")
            if m := re.search(r"operator page at (http://\S+)", line):
                url = m.group(1)
            if re.match(r"fleet-sim: uav-\d+ \(pid", line):
                t0 = time.monotonic()  # fleet-sim's clock starts with its drones
        opts = webdriver.ChromeOptions()
        opts.binary_location = "/usr/bin/chromium"
        for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1500,900", "--hide-scrollbars"):
            opts.add_argument(a)
        driver = webdriver.Chrome(options=opts, service=Service("/usr/bin/chromedriver"))
        driver.get(url)
        while time.monotonic() - t0 < args.at:
            line = sim.stdout.readline()  # keep the pipe drained
            if line.startswith("[ALERT") or "goes silent" in line:
                print(line, end="")
            if sim.poll() is not None:
                break
        with urllib.request.urlopen(url + "api/state", timeout=10) as r:
            state = json.loads(r.read())
        casualty = next((a.get("person") for a in state["alerts"] if a["type"] == "possible_casualty"), None)
        picked = driver.execute_script(CLICK_PERSON, casualty)
        if picked is not None:
            end = time.monotonic() + 15
            while time.monotonic() < end and not driver.find_element(By.ID, "crop").get_attribute("data-bytes"):
                time.sleep(0.2)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        driver.save_screenshot(str(args.out))
        print(f"wrote {args.out}: {len(state['uavs'])} UAVs, {len(state['people'])} people, {len(state['alerts'])} alerts; "
              f"crop {driver.find_element(By.ID, 'crop-info').text!r}")
    finally:
        if driver is not None:
            driver.quit()
        if sim.poll() is None:
            os.kill(sim.pid, signal.SIGTERM)
            try:
                sim.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(sim.pid, signal.SIGKILL)
    return 0


if __name__ == "__main__":
    sys.exit(main())
