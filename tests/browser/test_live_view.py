"""The live view (/ui/) in a real browser: Debian's headless Chromium, driven by selenium
through Debian's chromedriver, against the real server (the debug binary) that
`driftless replay` feeds with a drive through a GNSS outage.

Checks the fleet table's rows and values against the API, sorting and filtering, the
vehicle view's values against the API, that its drawing and plots are there, and that
the uncertainty it shows grows through the outage and shrinks after it; and, with
authentication on, that the page asks for a token and shows a vehicle's token only its
own vehicle. Screenshots are kept in target/ui-screenshots/ (the suite's artifacts).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest

# selenium must not look for drivers on the network: Debian's are the ones to use
os.environ.setdefault("SE_OFFLINE", "true")
from selenium import webdriver  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("DRIFTLESS_BIN", ROOT / "target" / "debug" / "driftless"))
DRIVE = ROOT / "tests" / "data" / "drives" / "sim-s21-000"
SHOTS = ROOT / "target" / "ui-screenshots"
# drive seconds: the filter runs from about 52 s; the outage 64-88 s; the drive ends at 120 s
OUTAGE = (64.0, 24.0)
SPEED = 3


def start_server(*flags: str):
    p = subprocess.Popen([str(BIN), "serve", "--grpc", "127.0.0.1:0", "--http", "127.0.0.1:0",
                          "--models", str(ROOT / "models"), *flags],
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = p.stdout.readline()
    grpc = line.split("gRPC on ")[1].split(",")[0].strip()
    http = line.split("HTTP on ")[1].strip()
    return p, grpc, f"http://{http}"


def stop(p: subprocess.Popen):
    p.terminate()
    try:
        p.wait(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()


def api(base: str, path: str, method: str = "GET", body=None, token: str | None = None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method)
    if data is not None:
        req.add_header("Content-Type", "application/json")
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read() or b"null")


@pytest.fixture(scope="module")
def browser():
    if not BIN.is_file():
        pytest.fail(f"{BIN} is missing: run cargo build first")
    o = webdriver.ChromeOptions()
    o.binary_location = "/usr/bin/chromium"
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
              "--window-size=1500,1100", "--no-first-run", "--disable-extensions"):
        o.add_argument(a)
    d = webdriver.Chrome(options=o, service=Service(executable_path="/usr/bin/chromedriver"))
    d.set_page_load_timeout(30)
    SHOTS.mkdir(parents=True, exist_ok=True)
    yield d
    d.quit()


def shot(d, name: str):
    path = SHOTS / f"{name}.png"
    d.save_screenshot(str(path))
    assert path.stat().st_size > 10_000, f"{path} looks empty"


def rows(d):
    """The table as the page shows it: {session_id: {column: text}}."""
    return d.execute_script("""
        const out = {};
        for (const tr of document.querySelectorAll('#table tbody tr')) {
          const r = {vehicle_id: tr.dataset.vehicle};
          for (const td of tr.querySelectorAll('td')) r[td.dataset.col] = td.textContent.trim();
          out[tr.dataset.session] = r;
        }
        return out;""")


def now_values(d):
    """The vehicle view's current values as the page shows them: {field: text}. Read in
    one script, as the rows are: the page redraws them every second, and an element
    found before a redraw and read after it is stale."""
    return d.execute_script("""
        const out = {};
        for (const e of document.querySelectorAll('#v-now dd')) out[e.dataset.field] = e.innerText.trim();
        return out;""")


def click(d, selector: str):
    """Clicks the element `selector` finds now (the table's rows are redrawn every second)."""
    d.execute_script("document.querySelector(arguments[0]).click()", selector)


def close_to(text: str, value, decimals: int) -> bool:
    """The page's `text` is `value` shown with `decimals` (either way of a rounding tie)."""
    if value is None:
        return text == "–"
    return abs(float(text) - value) <= 0.5 * 10 ** -decimals + 1e-9


def console_errors(d):
    try:
        logs = d.get_log("browser")
    except Exception:  # not every driver keeps the log
        return []
    return [e for e in logs if e.get("level") == "SEVERE"]


def test_fleet_table_and_vehicle_view_follow_a_replayed_outage(browser):
    d = browser
    server, grpc, base = start_server()
    replay = None
    try:
        # a vehicle that stays as it is (opened over REST, no samples) beside the replayed one
        parked = api(base, "/v1/sessions", "POST", {"vehicle_id": "parked-7", "velocity_source": "none"})
        replay = subprocess.Popen(
            [str(BIN), "replay", "--server", f"http://{grpc}", "--drive", str(DRIVE),
             "--speed", str(SPEED), "--outage", f"{OUTAGE[0]}:{OUTAGE[1]}", "--source", "evc-mamba"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

        d.get(base + "/ui/")
        WebDriverWait(d, 30).until(lambda d: len(rows(d)) == 2)
        page = rows(d)
        listed = {s["session_id"]: s for s in api(base, "/v1/sessions")["sessions"]}
        assert set(page) == set(listed)
        for sid, r in page.items():
            assert r["vehicle_id"] == listed[sid]["vehicle_id"]
        assert page[parked["session_id"]]["health"] == "waiting"
        driving = next(s for s in page if s != parked["session_id"])

        # sorting and filtering
        d.find_element(By.CSS_SELECTOR, 'th[data-key="vehicle_id"]').click()  # descending now
        order = d.execute_script(
            "return [...document.querySelectorAll('#table tbody tr')].map(tr => tr.dataset.vehicle)")
        assert order == sorted(order, reverse=True)
        d.find_element(By.ID, "filter").send_keys("parked")
        WebDriverWait(d, 5).until(lambda d: list(rows(d)) == [parked["session_id"]])
        d.find_element(By.ID, "filter").clear()
        d.execute_script("document.querySelector('#filter').dispatchEvent(new Event('input'))")

        # into the outage: the table says dead reckoning
        WebDriverWait(d, 90).until(
            lambda d: rows(d).get(driving, {}).get("dead_reckoning") == "yes"
            and float(rows(d)[driving]["since_gnss"]) > 4)
        # hold the vehicle still (its client paused), so that page and API show one moment
        replay.send_signal(signal.SIGSTOP)
        time.sleep(3.5)
        page = rows(d)
        fleet = {r["session_id"]: r for r in api(base, "/v1/fleet")["rows"]}
        r, p = fleet[driving], page[driving]
        assert p["source_in_use"] == r["source_in_use"] == "evc-mamba"
        assert p["monitor"] == r["monitor"]
        assert p["health"] == r["health"] == "ok"
        assert p["dead_reckoning"] == ("yes" if r["dead_reckoning"] else "no")
        assert close_to(p["since_gnss"], r["since_gnss"], 1)
        assert close_to(p["sigma_h"], r["sigma_h"], 2)
        assert close_to(p["protection_level"], r["protection_level"], 2)
        assert close_to(p["samples_per_s"], r["samples_per_s"], 0)
        shot(d, "fleet-table")

        # the vehicle view, still paused: its values are the API's
        click(d, f'tr[data-session="{driving}"] td[data-col="health"]')
        WebDriverWait(d, 15).until(lambda d: now_values(d).get("sigma_h") not in (None, "", "–"))
        trace = api(base, f"/v1/sessions/{driving}/trace")
        g = trace["glance"]
        now = now_values(d)
        assert trace["vehicle_id"] in d.find_element(By.ID, "v-title").text
        assert close_to(now["sigma_h"], g["sigma_h"], 2)
        assert close_to(now["protection_level"], g["protection_level"], 2)
        assert close_to(now["alert_limit_m"], trace["alert_limit_m"], 2)
        assert now["source_in_use"] == g["source_in_use"]
        assert len(trace["points"]) > 20 and len(trace["fixes"]) > 10
        # the track is drawn, and the three plots have every point of the trace
        inked = d.execute_script("""
            const c = document.querySelector('#track');
            const px = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0; for (let i = 3; i < px.length; i += 4) if (px[i]) n++;
            return n;""")
        assert inked > 2000, f"the track canvas has {inked} inked pixels"
        assert len(d.find_elements(By.CSS_SELECTOR, ".plots .uplot")) == 3
        shot(d, "vehicle-in-outage")

        # on through the outage and out of it: the uncertainty grows, then shrinks
        replay.send_signal(signal.SIGCONT)
        seen = []
        deadline = time.time() + 120
        while time.time() < deadline and replay.poll() is None:
            shown = now_values(d)
            text, since = shown.get("sigma_h", ""), shown.get("since_gnss", "")
            if text not in ("", "–"):
                seen.append((float(since) if since not in ("", "–") else None, float(text)))
            if len(seen) > 5 and seen[-1][0] is not None and seen[-1][0] < 1 and max(s for _, s in seen) > 0:
                # GNSS back: wait for the fixes to pull the ellipse in
                if seen[-1][1] < 0.5 * max(s for _, s in seen):
                    break
            time.sleep(0.5)
        sigmas = [s for _, s in seen]
        assert sigmas, "the vehicle view showed no sigma"
        peak = max(sigmas)
        assert peak > 1.5 * sigmas[0], f"sigma_h did not grow in the outage: {sigmas}"
        assert sigmas[-1] < 0.5 * peak, f"sigma_h did not shrink after it: {sigmas}"
        shot(d, "vehicle-after-outage")
        errors = console_errors(d)
        assert not errors, errors
    finally:
        if replay is not None and replay.poll() is None:
            replay.send_signal(signal.SIGCONT)
            replay.kill()
        stop(server)


def test_with_authentication_the_page_asks_for_a_token_and_shows_only_what_it_may(browser):
    d = browser
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([str(BIN), "keys", "token", "--out", tmp], check=True, stdout=subprocess.DEVNULL)
        key = str(Path(tmp) / "token-signing.pem")

        def token(subject: str, *flags: str) -> str:
            out = subprocess.run([str(BIN), "token", "--key", key, "--subject", subject,
                                  "--kid", "driftless-1", *flags],
                                 check=True, stdout=subprocess.PIPE, text=True)
            return out.stdout.strip()

        operator, car_a = token("ops", "--operator"), token("car-a")
        server, _, base = start_server("--jwks", str(Path(tmp) / "jwks.json"))
        try:
            a = api(base, "/v1/sessions", "POST", {"vehicle_id": "car-a", "velocity_source": "none"}, operator)
            b = api(base, "/v1/sessions", "POST", {"vehicle_id": "car-b", "velocity_source": "none"}, operator)

            def sign_in(t: str):
                d.execute_script("sessionStorage.clear()")
                d.get(base + "/ui/#/")
                d.refresh()
                WebDriverWait(d, 15).until(lambda d: d.find_element(By.ID, "login").is_displayed())
                d.find_element(By.ID, "token").send_keys(t)
                d.find_element(By.CSS_SELECTOR, "#login button").click()

            # no token: no rows, the sign-in form
            d.get(base + "/ui/")
            d.execute_script("sessionStorage.clear()")
            d.refresh()
            WebDriverWait(d, 15).until(lambda d: d.find_element(By.ID, "login").is_displayed())
            assert rows(d) == {}
            # a forged token is refused: the form again, with the reason
            sign_in(car_a[:-4] + ("AAAA" if not car_a.endswith("AAAA") else "BBBB"))
            WebDriverWait(d, 15).until(lambda d: d.find_element(By.ID, "login").is_displayed()
                                       and d.find_element(By.ID, "login-error").text)
            assert rows(d) == {}
            # a vehicle's token: its own vehicle only, even when it asks for another's
            sign_in(car_a)
            WebDriverWait(d, 15).until(lambda d: len(rows(d)) >= 1)
            time.sleep(1.5)
            assert list(rows(d)) == [a["session_id"]]
            d.get(base + f"/ui/#/vehicle/{b['session_id']}")
            WebDriverWait(d, 15).until(lambda d: d.find_element(By.ID, "v-ended").is_displayed())
            assert "car-b" not in d.find_element(By.ID, "v-title").text
            shot(d, "vehicle-token-refused-another")
            # the operator: every vehicle
            sign_in(operator)
            WebDriverWait(d, 15).until(lambda d: len(rows(d)) == 2)
            assert set(rows(d)) == {a["session_id"], b["session_id"]}
        finally:
            stop(server)
