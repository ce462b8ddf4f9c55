"""``nvsm serve``: the Flask app's JSON endpoint (Flask's test client) and its page in a real
headless browser (Debian's chromium driven by selenium; skipped where either is missing).

The run is a randomly initialised model (as in test_api.py: what is checked does not depend on the
weights); the photo is a render of its cuboid on black, made by the test; the detector is a stub
that finds one known box, so the page's numbers can be compared with ``run.predict`` on that box.
"""

from __future__ import annotations

import base64
import io
import logging
import shutil
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("flask", reason="nvsm serve needs Flask (pip install 'nvsm[app]')")

from common import make_run, png_header_only, render_photo  # noqa: E402
from nvsm.api import load_run  # noqa: E402
from nvsm.app import ServeConfig, create_app, require_flask, serve  # noqa: E402
from nvsm.app import server as server_module  # noqa: E402
from nvsm.cli import main  # noqa: E402
from nvsm.detect import Detection  # noqa: E402

BOX = (150.0, 100.0, 380.0, 190.0)
"""Where the test photo's object is, and what the stub detector finds."""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    r = load_run(make_run(tmp_path_factory.mktemp("app") / "run"))
    r.pose_config.steps = 5
    return r


@pytest.fixture(scope="module")
def photo(run) -> Image.Image:
    img = np.zeros((300, 500, 3), np.uint8)
    img[100:190, 150:380] = render_photo(run, (90, 230), 1000.0)
    return Image.fromarray(img)


def png(image: Image.Image) -> bytes:
    buf = io.BytesIO()
    image.save(buf, "PNG")
    return buf.getvalue()


def stub_detector(image, min_side=0.0):
    return [Detection(BOX, 0.87, "car")]


@pytest.fixture(scope="module")
def client(run):
    return create_app(run, stub_detector, ServeConfig(max_upload_mb=1.0)).test_client()


def post(client, data: bytes | None, **form):
    fields = {k: str(v) for k, v in form.items()}
    if data is not None:
        fields["image"] = (io.BytesIO(data), "photo.png")
    return client.post("/predict", data=fields, content_type="multipart/form-data")


def test_a_box_gives_the_pose_run_predict_gives_and_the_overlay(client, run, photo):
    r = post(client, png(photo), box="150,100,380,190")
    assert r.status_code == 200
    j = r.get_json()
    want = run.predict(photo, box=BOX).to_dict()
    ((got,),) = (j["objects"],)
    assert j["source"] == "box" and j["image_size"] == [300, 500]
    for k in ("azimuth_deg", "elevation_deg", "theta_deg", "distance", "confidence", "box"):
        assert got[k] == want[k], k
    assert "detector_score" not in got
    ov = Image.open(io.BytesIO(base64.b64decode(j["overlay"].split(",", 1)[1])))
    assert ov.format == "JPEG" and ov.size == photo.size
    # the yellow box is drawn where the black border of the photo was
    r_, g, b = ov.convert("RGB").getpixel((150, 145))
    assert r_ > 180 and g > 150 and b < 100
    # a JSON list is a box too; overlay=0 leaves the picture out
    j2 = post(client, png(photo), box="[150, 100, 380, 190]", overlay=0).get_json()
    assert j2["objects"][0]["azimuth_deg"] == got["azimuth_deg"] and "overlay" not in j2


def test_without_a_box_the_detector_finds_the_objects(client, run, photo):
    j = post(client, png(photo)).get_json()
    (got,) = j["objects"]
    assert j["source"] == "detector" and j["detector"] == "custom"
    assert (got["detector_score"], got["detector_label"], got["box"]) == (0.87, "car", list(BOX))
    assert got["azimuth_deg"] == run.predict(photo, box=BOX).to_dict()["azimuth_deg"]
    nothing = create_app(run, lambda image, min_side=0.0: []).test_client()
    assert post(nothing, png(photo)).get_json()["objects"] == []
    blind = create_app(run, None, detector_error="no weights").test_client()
    r = post(blind, png(photo))
    assert r.status_code == 422 and "no weights" in r.get_json()["error"] and "draw a box" in r.get_json()["error"]


def test_bad_uploads_get_a_4xx_and_the_server_goes_on(client, photo, tmp_path):
    data = png(photo)
    bomb = png_header_only(tmp_path / "bomb.png", 15000, 15000).read_bytes()  # 225 Mpixels in a few kB
    noisy = Image.fromarray(np.random.default_rng(0).integers(0, 256, (700, 700, 3), dtype=np.uint8))
    cases = [
        (post(client, None), 400, "no file in the form field 'image'"),
        (post(client, b"not an image at all"), 400, "not an image file"),
        (post(client, b""), 400, "empty"),
        (post(client, data[: len(data) // 2]), 400, "cannot decode"),
        (post(client, png(noisy)), 413, "over 1 MB"),  # 1.4 MB over the app's 1 MB
        (post(client, bomb), 413, "decompression bomb"),
        (post(client, data, box="1,2,3"), 400, "box: expected x0,y0,x1,y1"),
        (post(client, data, box="10,10,12,12"), 400, "too small"),
        (post(client, data, focal="-3"), 400, "focal"),
    ]
    for r, status, text in cases:
        assert r.status_code == status, (text, r.get_json())
        assert text in r.get_json()["error"], (text, r.get_json())
    assert post(client, data, box="150,100,380,190").status_code == 200


def test_the_pixel_limit_is_read_from_the_header(run, photo):
    small = create_app(run, None, ServeConfig(max_pixels=100_000)).test_client()
    r = post(small, png(photo), box="150,100,380,190")  # 500 x 300 = 150000 pixels
    assert r.status_code == 413 and "150000 pixels, over the 100000 accepted" in r.get_json()["error"]


def test_the_page_and_info(client, run):
    page = client.get("/")
    assert page.status_code == 200 and page.mimetype == "text/html"
    html = page.get_data(as_text=True)
    assert 'id="file"' in html and 'class="dial"' in html and 'fetch("/predict"' in html
    info = client.get("/info").get_json()
    assert (info["category"], info["method"], info["detector"]) == ("car", "nemo", "custom")


def test_without_flask_the_command_says_how_to_install_it(monkeypatch, run, caplog):
    monkeypatch.setitem(sys.modules, "flask", None)  # import flask raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'nvsm\[app\]'"):
        require_flask()
    assert main(["serve", "--run", str(run.path)]) == 2
    assert "pip install 'nvsm[app]'" in caplog.text


@pytest.mark.parametrize(
    "host, said", [("127.0.0.1", "localhost only"), ("0.0.0.0", "other machines on that network can reach it")]
)
def test_the_startup_log_says_who_can_reach_it(monkeypatch, run, caplog, host, said):
    bound = []

    class FakeServer:
        server_port = 8123

        def serve_forever(self):
            pass

        def server_close(self):
            pass

    def fake_make_server(h, port, app, threaded):
        bound.append((h, port))
        return FakeServer()

    import werkzeug.serving

    monkeypatch.setattr(werkzeug.serving, "make_server", fake_make_server)
    monkeypatch.setattr(server_module, "create_app", lambda *a, **k: None)
    caplog.set_level(logging.INFO)
    serve(run, ServeConfig(host=host, port=8123), detect=None)
    assert bound == [(host, 8123)]
    assert f"http://{host}:8123/" in caplog.text and said in caplog.text


# ------------------------------------------------------------------------------- the browser test


def chromium_driver(profile: Path):
    """A headless chromium for a closed network (no sandbox: tests run as root), or skip."""
    webdriver = pytest.importorskip("selenium.webdriver", reason="the browser test needs selenium (pip)")
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if not browser or not driver:
        pytest.skip("no chromium and chromedriver here (Debian: apt-get install chromium chromium-driver)")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    for flag in (
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--window-size=1200,1000",
        f"--user-data-dir={profile}",
    ):
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(executable_path=driver), options=opts)


@pytest.fixture
def live_url(run):
    """The app on a free localhost port, served from a thread."""
    from werkzeug.serving import make_server

    srv = make_server("127.0.0.1", 0, create_app(run, stub_detector), threaded=True)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{srv.server_port}/"
    srv.shutdown()
    srv.server_close()


def wait_done(browser, timeout: float = 120.0) -> str:
    from selenium.webdriver.support.ui import WebDriverWait

    WebDriverWait(browser, timeout).until(
        lambda b: b.execute_script("return document.body.dataset.state") in ("done", "error")
    )
    return browser.execute_script("return document.body.dataset.state")


def cells(browser) -> list[dict[str, str]]:
    return browser.execute_script(
        "return [...document.querySelectorAll('#results tbody tr')].map(tr => Object.fromEntries("
        "[...tr.querySelectorAll('td[class]')].map(td => [td.className, td.textContent])))"
    )


@pytest.mark.slow
def test_the_page_in_a_headless_browser(run, photo, live_url, tmp_path):
    """~10 s: upload a photo, see the detected box's cuboid and numbers; then draw a box by hand."""
    browser = chromium_driver(tmp_path / "profile")
    try:
        from selenium.webdriver.common.action_chains import ActionChains
        from selenium.webdriver.common.by import By

        path = tmp_path / "street.png"
        photo.save(path)
        browser.get(live_url)
        browser.find_element(By.ID, "file").send_keys(str(path))
        assert wait_done(browser) == "done", browser.find_element(By.ID, "status").text
        want = run.predict(photo, box=BOX)
        (row,) = cells(browser)
        assert row["source"] == "car" and row["score"] == "0.87" and row["box"] == "150.0, 100.0, 380.0, 190.0"
        assert row["azimuth"] == f"{np.degrees(want.azimuth):.1f}\u00b0"
        assert row["elevation"] == f"{np.degrees(want.elevation):.1f}\u00b0"
        assert row["theta"] == f"{np.degrees(want.theta):.1f}\u00b0"
        assert row["distance"] == f"{want.distance:.2f}" and row["confidence"] == f"{want.confidence:.3f}"
        dial = browser.find_element(By.CSS_SELECTOR, "svg.dial")
        assert dial.get_attribute("data-azimuth") == f"{np.degrees(want.azimuth):.1f}"
        # the overlay is on the page's canvas: the yellow box where the photo is black
        px = browser.execute_script(
            "const c = document.getElementById('view'); return [c.width, c.height, "
            "...c.getContext('2d').getImageData(150, 145, 1, 1).data]"
        )
        assert px[:2] == [500, 300] and px[2] > 180 and px[3] > 150 and px[4] < 100, px
        # drag a box on the canvas (500 x 300 at its own size): offsets from its centre (250, 150)
        canvas = browser.find_element(By.ID, "view")
        browser.execute_script("document.body.dataset.state = 'busy'")
        ActionChains(browser).move_to_element_with_offset(canvas, -110, -55).click_and_hold().move_by_offset(
            240, 100
        ).release().perform()
        assert wait_done(browser) == "done", browser.find_element(By.ID, "status").text
        (row,) = cells(browser)
        assert row["source"] == "your box" and row["score"] == ""
        drawn = [float(v) for v in row["box"].split(",")]
        assert np.allclose(drawn, [140, 95, 380, 195], atol=3), drawn
        by_hand = run.predict(photo, box=drawn)
        assert row["azimuth"] == f"{np.degrees(by_hand.azimuth):.1f}\u00b0"
    finally:
        browser.quit()


def test_serve_refuses_a_detector_asked_for_that_cannot_load(run, tmp_path, caplog):
    """Detection options given: a detector that cannot load is an error (exit 2), not a warning."""
    assert main(["serve", "--run", str(run.path), "--detector-weights", str(tmp_path / "none.pth")]) == 2
    assert "--detector-weights" in caplog.text and "no such file" in caplog.text
    with pytest.raises(SystemExit) as bad:  # argparse: a port out of range
        main(["serve", "--run", str(run.path), "--port", "70000"])
    assert bad.value.code == 2


def test_a_request_leaves_the_servers_thread_count_as_it_was(two_threads, client, photo):
    """The request handler predicts under the pose settings' thread count and hands the server's
    (here 2) back, for a good request and for a bad one."""
    import torch

    assert post(client, png(photo), box="150,100,380,190").status_code == 200
    assert torch.get_num_threads() == 2
    assert post(client, png(photo), box="150,100,140,190").status_code == 400
    assert torch.get_num_threads() == 2
