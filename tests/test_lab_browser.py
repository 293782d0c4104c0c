"""The lab service in a real browser: Debian's chromium, headless, driven by Selenium through
Debian's chromedriver (.ci/run installs both; never a downloaded browser or driver).

A student logs in, submits BC on the emulated rig (the rig in maintenance: the page says queued;
back in service: gating, running, the live plot moving), sees the figures and downloads the .rrd
(``rerun rrd verify`` passes); a second student can neither open nor cancel it. An instructor
aborts a running experiment from its page and the pump is off within one sample period, on the
emulated board's own clock (the board runs as its own process, as a real one outlives a run).
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pytest

from labnet import free_port
from labweb import Board, Service, rig_without_board, rrd_verify, twotank_lab, write_config

pytestmark = pytest.mark.realtime  # realtime rig runs: in the realtime group (tests/conftest.py)

CHROMIUM, DRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
TS_S = 0.1  #: the scenario's sample period (paper-nominal)


def _missing() -> str | None:
    if not (os.path.exists(CHROMIUM) and os.path.exists(DRIVER)):
        return "chromium and chromium-driver (Debian packages) are not installed"
    try:
        import selenium  # noqa: F401  (the test extra)
    except ImportError:
        return "selenium (the test extra) is not installed"
    return None


if _missing():
    if os.environ.get("CI") == "true":
        raise RuntimeError(f"the browser tests need their tools under CI: {_missing()}")
    pytest.skip(_missing(), allow_module_level=True)

from selenium import webdriver  # noqa: E402  (after the check above says it is there)
from selenium.common.exceptions import StaleElementReferenceException  # noqa: E402
from selenium.webdriver.chrome.service import Service as DriverService  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import Select, WebDriverWait  # noqa: E402


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A service with the emulated rig (its board a process of its own, per test) and a simulation
    target; a student ``ann``, a student ``ben``, an instructor ``ida``."""
    tmp = tmp_path_factory.mktemp("lab-browser")
    deploy, rig, link = rig_without_board(tmp)
    port = free_port()
    cfg = write_config(tmp / "lab.toml", port, tmp / "data", f"""
[targets.rig1]
kind = "rig"
deploy = "{deploy}"
label = "Rig 1"
[targets.sim]
kind = "simulation"
deploy = "{Path(__file__).parents[1] / 'deploy' / 'paper-nominal.toml'}"
""")
    for name, role, pw in (("ann", "student", "ann-password"), ("ben", "student", "ben-password"),
                           ("ida", "instructor", "ida-password")):
        p = twotank_lab("user", "add", name, "--role", role, "--config", str(cfg), stdin=pw + "\n")
        assert p.returncode == 0, p.stderr
    svc = Service(cfg, port, tmp / "service.log").start()
    yield {"svc": svc, "tmp": tmp, "rig": rig, "link": link, "base": f"http://127.0.0.1:{port}"}
    svc.stop()


@pytest.fixture
def board(lab):
    b = Board(lab["rig"], lab["link"], lab["tmp"] / f"board-{time.monotonic_ns()}.log")
    yield b
    b.stop()


@pytest.fixture
def browser(tmp_path):
    o = webdriver.ChromeOptions()
    o.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
              f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,1000"):
        o.add_argument(a)
    o.add_experimental_option("prefs", {"download.default_directory": str(tmp_path / "downloads"),
                                        "download.prompt_for_download": False})
    d = webdriver.Chrome(service=DriverService(DRIVER), options=o)
    d.set_page_load_timeout(30)
    yield d
    d.quit()


def log_in(d, base: str, name: str, password: str) -> None:
    d.get(base + "/login")
    d.find_element(By.ID, "name").send_keys(name)
    d.find_element(By.ID, "password").send_keys(password)
    d.find_element(By.ID, "login").click()
    WebDriverWait(d, 10).until(lambda d: d.find_elements(By.ID, "who"))
    assert name in d.find_element(By.ID, "who").text


def state_of(d) -> str:
    return d.find_element(By.ID, "state").text


def wait(d, timeout_s: float, until):
    """WebDriverWait's until(), through the page's own reloads (it reloads at each change of state)."""
    return WebDriverWait(d, timeout_s, poll_frequency=0.1, ignored_exceptions=[StaleElementReferenceException]).until(until)


def wait_state(d, states, timeout_s: float) -> str:
    return wait(d, timeout_s, lambda d: d.find_elements(By.ID, "state") and state_of(d) in states and state_of(d))


def test_a_student_submits_bc_on_the_rig_watches_it_and_downloads_the_recording(lab, board, browser):
    d, base = browser, lab["base"]
    ida = lab["svc"].web()
    ida.login("ida", "ida-password")
    assert ida.post("/admin/maintenance", {"rig": "rig1", "on": "1", "note": "refilling"}).status == 303
    log_in(d, base, "ann", "ann-password")
    Select(d.find_element(By.ID, "target")).select_by_value("rig1")
    Select(d.find_element(By.ID, "law")).select_by_visible_text("bc")
    d.find_element(By.ID, "duration_s").send_keys("8")
    d.find_element(By.ID, "points").send_keys("0 5\n8 6")  # the pump on from the first sample
    d.find_element(By.ID, "submit").click()
    assert wait_state(d, ("queued",), 10) == "queued"  # the rig is in maintenance: it waits
    assert "maintenance" in d.find_element(By.ID, "position").text
    eid = int(d.current_url.rsplit("/", 1)[1])
    assert ida.post("/admin/maintenance", {"rig": "rig1", "on": "0"}).status == 303
    assert wait_state(d, ("running",), 30) == "running"  # the page reloads itself on each change
    canvas = wait(d, 20, lambda d: d.find_elements(By.ID, "live") and d.find_element(By.ID, "live"))
    wait(d, 20, lambda d: int(canvas.get_attribute("data-points") or 0) > 5)
    n1, t1 = int(canvas.get_attribute("data-points")), float(canvas.get_attribute("data-last-t"))
    time.sleep(1.5)
    n2, t2 = int(canvas.get_attribute("data-points")), float(canvas.get_attribute("data-last-t"))
    assert n2 > n1 + 5 and t2 > t1 + 0.5, (n1, t1, n2, t2)  # the live plot moves, in experiment time too
    assert d.find_elements(By.CSS_SELECTOR, "#internals tr"), "the controller's internals are shown"
    history = [t["state"] for t in ida.status(eid)["transitions"]]
    assert history[:3] == ["queued", "gating", "running"], history
    assert wait_state(d, ("completed",), 40) == "completed"
    figs = wait(d, 40, lambda d: d.find_elements(By.CSS_SELECTOR, "#figures img"))
    assert {f.get_attribute("alt") for f in figs} >= {"fig_levels.svg", "fig_pump.svg"}
    assert all(d.execute_script("return arguments[0].complete && arguments[0].naturalWidth > 0", f) for f in figs)
    assert d.find_elements(By.CSS_SELECTOR, "#metrics tr")
    link = next(a for a in d.find_elements(By.CSS_SELECTOR, "#downloads a") if a.text.endswith(".rrd"))
    name = link.text
    link.click()
    dl = Path(d.capabilities["chrome"]["userDataDir"]).parent / "downloads" / name
    deadline = time.monotonic() + 20
    while not dl.is_file() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert dl.is_file(), f"no download at {dl}"
    v = rrd_verify(dl)
    assert v.returncode == 0, v.stdout + v.stderr
    # a second student: neither the page, its files, its status nor a cancel
    ben = lab["svc"].web()
    ben.login("ben", "ben-password")
    for path in (f"/experiments/{eid}", f"/experiments/{eid}/status.json", f"/experiments/{eid}/files/{name}"):
        r = ben.get(path)
        assert r.status == 404 and f"no experiment #{eid} of yours" in r.msg, (path, r)
    r = ben.post(f"/experiments/{eid}/cancel", {})
    assert r.status == 404 and f"no experiment #{eid} of yours" in r.msg
    assert ida.status(eid)["state"] == "completed"


def test_an_instructor_aborts_a_running_experiment_and_the_pump_is_off_within_one_period(lab, board, browser):
    d, base = browser, lab["base"]
    ann = lab["svc"].web()
    ann.login("ann", "ann-password")
    # a reference that rises the whole run: the pump is on when the abort comes
    eid = ann.submit(scenario="paper-nominal", target="rig1", law="bc", duration_s="60", points="0 5\n60 8")
    ann.wait_state(eid, ("running",), 30)
    log_in(d, base, "ida", "ida-password")
    d.get(f"{base}/experiments/{eid}")
    canvas = wait(d, 20, lambda d: d.find_elements(By.ID, "live") and d.find_element(By.ID, "live"))
    wait(d, 30, lambda d: int(canvas.get_attribute("data-points") or 0) > 20 and float(canvas.get_attribute("data-last-u")) > 0.5)
    d.find_element(By.ID, "abort").click()
    assert wait_state(d, ("aborted",), 30) == "aborted"
    s = ann.status(eid)
    mv, by, t_off = board.stop()
    assert mv == 0 and by == "a host command", (mv, by)  # the rig bridge's 0 V, not the board's watchdog
    lag = t_off - s["abort_requested"]
    assert 0 <= lag <= TS_S, f"the pump went off {lag * 1e3:.0f} ms after the abort was sent (one period: {TS_S * 1e3:.0f} ms)"
    assert "aborted by ida" in s["message"]
