"""The plan viewer (``GET /``) and the offline API documentation, against a real
``vsplan serve``: the page, its assets and its routes over HTTP, then the page itself in a
real headless Chromium (Debian's ``chromium`` and ``chromedriver``, driven by selenium):
a shipped scene planned from ``/?scene=NAME`` with no user action, one trajectory per mark,
the slider moving the marks along s*(t), an invalid request showing the service's error,
and ``/docs`` and ``/redoc`` rendering with every request to the service itself.  The
browser tests are skipped, loudly, where no Chromium is installed (``.ci/run`` installs
it); a screenshot of the paper-like plan is written to ``out/test-artifacts/``."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import time
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import urljoin, urlparse

import httpx
import numpy as np
import pytest

from vsplan.planner.barriers import polygon_distance

from conftest import load_scene, request_of, start_serve, stop_serve

ARTIFACTS = Path(__file__).resolve().parents[1] / "out" / "test-artifacts"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


@pytest.fixture(scope="module")
def server():
    env = os.environ | {"VSPLAN_TIMEOUT_S": "60", "VSPLAN_LOG_LEVEL": "warning"}
    proc, url = start_serve([], env, subprocess.PIPE)
    yield url
    stop_serve(proc)


class _Links(HTMLParser):
    """Every ``src`` and ``href`` of a page."""

    def __init__(self) -> None:
        super().__init__()
        self.links: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.links += [v for k, v in attrs if k in ("src", "href") and v]


def _links(html: str) -> list[str]:
    parser = _Links()
    parser.feed(html)
    return parser.links


@pytest.mark.parametrize("path", ["/", "/docs", "/redoc"])
def test_pages_load_only_what_the_service_serves(server, path):
    """200 HTML itself (no redirect); every src and href is on the service and answers 200;
    no script or page names another host (the SVG namespace is a name, not a fetch)."""
    r = httpx.get(server + path, follow_redirects=False)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    links = _links(r.text)
    assert links, "the page loads nothing?"
    for link in links:
        url = urljoin(server + path, link)
        assert urlparse(url).netloc == urlparse(server).netloc, link
        assert httpx.get(url).status_code == 200, link
    for link in links:
        if link.endswith((".js", ".html")):
            text = httpx.get(urljoin(server, link)).text
            if "viewer" in link:
                hosts = set(re.findall(r"https?://([^/\"'\s]+)", text)) - {"www.w3.org"}
                assert not hosts, hosts
    assert not re.search(r"https?://(?!www\.w3\.org)", r.text), "an absolute URL in the page"


def test_viewer_scene_routes(server):
    names = httpx.get(server + "/viewer/scenes").json()
    assert "paper-like" in names["names"] and names["planner_fields"][:3] == [
        "camera",
        "initial",
        "desired",
    ]
    scene = httpx.get(server + "/viewer/scenes/paper-like").json()
    assert scene["request"] == request_of(load_scene("paper-like"))
    assert scene["faces"] == load_scene("paper-like")["faces"]
    r = httpx.get(server + "/viewer/scenes/no-such-scene")
    assert r.status_code == 404 and r.json()["detail"]["code"] == "not_found"


def test_viewer_constraints_are_the_distances_of_the_planned_samples(server):
    """Border clearances and occlusion distances at every sample against independent
    truth (the four limits written out; barriers' numpy ``polygon_distance``, the oracle of
    the compiled distances, one sample at a time), and the plan's minima."""
    req = request_of(load_scene("paper-like"))
    plan = httpx.post(server + "/plan", json=req, timeout=60).json()
    got = httpx.post(
        server + "/viewer/constraints", json={"request": req, "features": plan["features"]}
    ).json()
    px = np.asarray(plan["features"])
    W, H = req["camera"]["width"], req["camera"]["height"]
    want = np.minimum.reduce([px[..., 0], W - px[..., 0], px[..., 1], H - px[..., 1]])
    np.testing.assert_allclose(got["border_px"], want, atol=1e-12)
    (c,) = req["occlusions"]
    occ = [polygon_distance(p[c["point"]], p[c["polygon"]])[0] for p in px]
    np.testing.assert_allclose(np.asarray(got["occlusion_px"])[:, 0], occ, atol=1e-9)
    d = plan["diagnostics"]
    assert np.min(want) >= d["min_border_px"] - 1e-9  # the plan's minimum covers the splines
    assert np.min(occ) >= d["min_occlusion_px"][0] - 1e-9


@pytest.mark.parametrize(
    "body, code, field",
    [
        ({"request": {}}, "invalid_input", None),
        ({"request": {}, "features": [[[0, 0]]]}, "invalid_input", "camera"),
        ("paper-like-features-of-3-marks", "invalid_input", "features"),
        ("paper-like-text", "invalid_input", "features"),
        ([], "invalid_input", None),
    ],
)
def test_viewer_constraints_refuse_what_they_cannot_measure(server, body, code, field):
    req = request_of(load_scene("paper-like"))
    if body == "paper-like-features-of-3-marks":
        body = {"request": req, "features": [[[1.0, 2.0]] * 3]}
    elif body == "paper-like-text":
        body = {"request": req, "features": [[["1", "2"]] * len(req["initial"])]}
    r = httpx.post(server + "/viewer/constraints", json=body)
    detail = r.json()["detail"]
    assert r.status_code == 422 and detail["code"] == code and detail["field"] == field
    r = httpx.post(
        server + "/viewer/constraints",
        content=b'{"request": ',
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 400 and r.json()["detail"]["code"] == "invalid_json"


@pytest.mark.parametrize(
    "features",
    [
        "huge",  # regression: distances overflowed to inf and the answer was a 500
        "booleans",  # regression: [true, 3.0] was read as [1, 3]
    ],
)
def test_viewer_constraints_refuse_pixels_they_cannot_be(server, features):
    req = request_of(load_scene("paper-like"))
    n = len(req["initial"])
    if features == "huge":
        px = [[[1e308 * (-1) ** j, 1e308] for j in range(n)]]
    else:
        px = [[[True, 3.0]] + [[1.0, 2.0]] * (n - 1)]
    r = httpx.post(server + "/viewer/constraints", json={"request": req, "features": px})
    assert r.status_code == 422 and r.json()["detail"]["field"] == "features", r.text


def test_viewer_constraints_want_json_as_plan_does(server):
    """Regression: text/plain bodies (which a web page may send without asking) were read."""
    req = request_of(load_scene("paper-like"))
    body = json.dumps({"request": req, "features": [req["initial"]]})
    r = httpx.post(
        server + "/viewer/constraints", content=body, headers={"content-type": "text/plain"}
    )
    assert r.status_code == 415 and r.json()["detail"]["code"] == "unsupported_media_type"
    ok = httpx.post(
        server + "/viewer/constraints", content=body, headers={"content-type": "application/json"}
    )
    assert ok.status_code == 200


# -- in a real browser ----------------------------------------------------------------------
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None or CHROMEDRIVER is None,
    reason="NO BROWSER TEST: Debian's chromium and chromium-driver are not installed "
    "(apt-get install chromium chromium-driver; .ci/run installs them)",
)


@pytest.fixture(scope="module")
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
        options.add_argument(arg)
    options.add_argument("--window-size=1500,1100")
    options.set_capability("goog:loggingPrefs", {"performance": "ALL", "browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


def _wait(driver, condition, timeout=60.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        value = condition()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"not within {timeout} s: {condition}")


def _state(driver) -> str:
    return driver.execute_script("return document.body.dataset.state || ''")


def _requested_hosts(driver) -> set[str]:
    """The hosts of every request the page sent (those its Content-Security-Policy blocked
    never left the browser)."""
    sent, blocked = {}, set()
    for entry in driver.get_log("performance"):
        msg = json.loads(entry["message"])["message"]
        params = msg.get("params", {})
        if msg.get("method") == "Network.requestWillBeSent":
            url = params["request"]["url"]
            if not url.startswith(("data:", "blob:", "about:")):
                sent[params["requestId"]] = urlparse(url).netloc
        elif msg.get("method") == "Network.loadingFailed" and params.get("blockedReason"):
            blocked.add(params["requestId"])
    return {host for rid, host in sent.items() if rid not in blocked}


def _marks(driver) -> np.ndarray:
    return np.array(
        driver.execute_script(
            "return [...document.querySelectorAll('#current-marks circle')]"
            ".map(c => [Number(c.getAttribute('cx')), Number(c.getAttribute('cy'))])"
        )
    )


@needs_chromium
def test_the_page_plans_a_shipped_scene_and_the_slider_moves_the_marks(server, browser):
    from selenium.webdriver.common.by import By

    req = request_of(load_scene("paper-like"))
    n = len(req["initial"])
    browser.get_log("performance")  # drop what came before
    browser.get(server + "/?scene=paper-like")
    _wait(browser, lambda: _state(browser) in ("planned", "error"))
    assert _state(browser) == "planned", browser.find_element(By.ID, "error").text
    paths = browser.find_elements(By.CSS_SELECTOR, "svg#image path.trajectory")
    assert len(paths) == n
    assert {p.get_attribute("data-mark") for p in paths} == {str(j) for j in range(n)}
    # at t = 0 the marks are at the initial image, at the end at the desired one
    np.testing.assert_allclose(_marks(browser), req["initial"], atol=1e-6)
    slider = browser.find_element(By.ID, "time")
    browser.execute_script(
        "arguments[0].value = 500; arguments[0].dispatchEvent(new Event('input'))", slider
    )
    half = _marks(browser)
    assert np.abs(half - np.asarray(req["initial"])).max() > 10.0
    plan = httpx.post(server + "/plan", json=req, timeout=60).json()
    T = plan["times"][-1]
    k = int(np.searchsorted(plan["times"], T / 2))
    near = np.asarray(plan["features"][k - 1 : k + 1])  # the samples around T/2
    assert np.all(half >= near.min(axis=0) - 2.0) and np.all(half <= near.max(axis=0) + 2.0)
    browser.execute_script(
        "arguments[0].value = 1000; arguments[0].dispatchEvent(new Event('input'))", slider
    )
    np.testing.assert_allclose(_marks(browser), req["desired"], atol=1e-6)
    label = browser.find_element(By.ID, "time-label").text
    assert f"{T:.2f} s" in label
    # the charts and the diagnostics are there; the occlusion polygon is drawn
    assert len(browser.find_elements(By.CSS_SELECTOR, "#chart-rho polyline")) == n
    assert browser.find_elements(By.CSS_SELECTOR, "#chart-dist polyline[data-series='occlusion-0']")
    assert len(browser.find_elements(By.CSS_SELECTOR, "#occlusions polygon")) == 1
    assert "potential_field" in browser.find_element(By.ID, "diagnostics").text
    assert browser.find_element(By.ID, "download").get_attribute("href").startswith("blob:")
    assert _requested_hosts(browser) == {urlparse(server).netloc}
    browser.execute_script(
        "arguments[0].value = 350; arguments[0].dispatchEvent(new Event('input'))", slider
    )
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    browser.save_screenshot(str(ARTIFACTS / "viewer-paper-like.png"))
    assert (ARTIFACTS / "viewer-paper-like.png").stat().st_size > 10_000


@needs_chromium
def test_an_invalid_request_shows_the_services_error(server, browser):
    from selenium.webdriver.common.by import By

    bad = request_of(load_scene("paper-like"))
    bad["initial"] = bad["initial"][:3]  # 3 marks against 11 desired ones
    want = httpx.post(server + "/plan", json=bad).json()["detail"]
    browser.get(server + "/")
    _wait(browser, lambda: browser.find_elements(By.CSS_SELECTOR, "#scene-select option")[1:])
    box = browser.find_element(By.ID, "request-text")
    browser.execute_script("arguments[0].value = arguments[1]", box, json.dumps(bad))
    browser.find_element(By.ID, "plan-text").click()
    _wait(browser, lambda: _state(browser) == "error")
    text = browser.find_element(By.ID, "error").text
    assert want["message"] in text and want["code"] in text and "HTTP 422" in text
    # a scene file (not a request) is planned as its request
    browser.execute_script(
        "arguments[0].value = arguments[1]", box, json.dumps(load_scene("mixed-1-004"))
    )
    browser.find_element(By.ID, "plan-text").click()
    _wait(browser, lambda: _state(browser) == "planned")
    n = len(load_scene("mixed-1-004")["initial"])
    assert len(browser.find_elements(By.CSS_SELECTOR, "path.trajectory")) == n
    assert not browser.find_element(By.ID, "error").is_displayed()


@needs_chromium
def test_long_and_normalized_requests_are_drawn_in_pixels(server, browser):
    """Regressions: a long plan's distances went over the body limit and vanished; the
    marks of a normalized request were drawn at their normalized values (near 0)."""
    from selenium.webdriver.common.by import By

    from vsplan.planner.camera import Camera

    req = request_of(load_scene("paper-like"))
    cam = Camera.from_dict(req["camera"])
    norm = dict(
        req,
        coordinates="normalized",
        initial=cam.normalize(np.asarray(req["initial"])).tolist(),
        desired=cam.normalize(np.asarray(req["desired"])).tolist(),
        step=0.0015,
    )
    browser.get(server + "/")
    _wait(browser, lambda: browser.find_elements(By.CSS_SELECTOR, "#scene-select option")[1:])
    box = browser.find_element(By.ID, "request-text")
    browser.execute_script("arguments[0].value = arguments[1]", box, json.dumps(norm))
    browser.find_element(By.ID, "plan-text").click()
    _wait(browser, lambda: _state(browser) in ("planned", "error"))
    assert _state(browser) == "planned", browser.find_element(By.ID, "error").text
    circles = np.array(
        browser.execute_script(
            "return [...document.querySelectorAll('#initial-marks circle')]"
            ".map(c => [Number(c.getAttribute('cx')), Number(c.getAttribute('cy'))])"
        )
    )
    np.testing.assert_allclose(circles, req["initial"], atol=1e-6)
    assert browser.find_elements(By.CSS_SELECTOR, "#chart-dist polyline[data-series='occlusion-0']")
    assert "distances at every" in browser.find_element(By.ID, "dist-note").text


@needs_chromium
@pytest.mark.parametrize("path, marker", [("/docs", ".swagger-ui .info"), ("/redoc", "h1")])
def test_api_docs_render_offline(server, browser, path, marker):
    from selenium.webdriver.common.by import By

    browser.get_log("performance")
    browser.get(server + path)
    title = _wait(
        browser,
        lambda: [e.text for e in browser.find_elements(By.CSS_SELECTOR, marker) if e.text],
        timeout=30,
    )
    assert "vsplan" in title[0]
    assert "Plan image trajectories" in _wait(
        browser, lambda: browser.find_element(By.TAG_NAME, "body").text, timeout=30
    )
    assert _requested_hosts(browser) == {urlparse(server).netloc}
