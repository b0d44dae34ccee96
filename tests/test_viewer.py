"""``perceptcore view``: the server's routes and its refusals, and both pages driven in a real
headless Chromium (Selenium)."""

import http.client
import json
import re
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys

from perceptcore.cli import main
from perceptcore.viewer import ViewerServer, open_target

JOINTS = 4


@pytest.fixture(scope="module")
def runs(tmp_path_factory, tiny_arm4):
    """A k-NN-FLOW run, a model file of it with an inverse model, and a robust track of a smooth
    trajectory."""
    from perceptcore.data import sim

    work = tmp_path_factory.mktemp("view")
    smooth = sim.generate(
        work / "smooth.h5", mode="smooth", trajectories=1, frames=30, image_size=32, splits="test=1.0", progress=False
    )
    common = ["--data", str(tiny_arm4), "--device", "cpu", "--batch-size", "16"]
    forward = ["train", "forward", "--model", "knnflow", "--k", "2", "--epochs", "1", *common]
    assert main([*forward, "-o", str(work / "knn2")]) == 0
    assert main(["train", "inverse", "--epochs", "2", *common, "-o", str(work / "inv")]) == 0
    model = work / "robot.pcm"
    assert main(["export", "--forward", str(work / "knn2"), "--inverse", str(work / "inv"), "-o", str(model)]) == 0
    assert main(["export", "--inverse", str(work / "inv"), "-o", str(work / "inverse_only.pcm")]) == 0
    assert main(["track", str(model), str(smooth), "--robust", "-o", str(work / "track")]) == 0
    return {"run": work / "knn2", "model": model, "inverse_only": work / "inverse_only.pcm", "track": work / "track"}


class View:
    """``perceptcore view TARGET --no-browser --port 0`` as a user starts it, in a subprocess."""

    def __init__(self, target):
        command = [sys.executable, "-m", "perceptcore.cli", "view", str(target), "--no-browser", "--port", "0"]
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.process.stdout.readline()
        match = re.search(r"at (http://127\.0\.0\.1:\d+/)", line)
        assert match, line + self.process.stderr.read()
        self.url = match.group(1)

    def stop(self) -> int:
        self.process.terminate()
        self.process.communicate(timeout=30)
        return self.process.returncode


@pytest.fixture(scope="module")
def model_view(runs):
    view = View(runs["run"])
    yield view
    assert view.stop() == 0, "SIGTERM ends the server cleanly"


@pytest.fixture(scope="module")
def track_view(runs):
    view = View(runs["track"])
    yield view
    assert view.stop() == 0


def wait_for(condition, what, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def renders(browser) -> int:
    return int(browser.execute_script("return document.body.dataset.renders || '0'"))


def test_model_page_has_a_slider_per_joint_and_each_moves_the_prediction(chromium, model_view):
    chromium.get(model_view.url)
    wait_for(lambda: renders(chromium) >= 1, "the first render")
    sliders = chromium.find_elements(By.CSS_SELECTOR, "input[type=range]")
    assert len(sliders) == JOINTS and all(s.is_displayed() for s in sliders)
    names = [e.text for e in chromium.find_elements(By.CSS_SELECTOR, "label.joint .name")]
    assert names == [f"lbr_iiwa_joint_{j}" for j in range(1, JOINTS + 1)]
    prediction = chromium.find_element(By.ID, "prediction")
    for j, slider in enumerate(sliders):
        before, shown, count = (
            prediction.screenshot_as_png,
            chromium.find_element(By.ID, f"value-{j}").text,
            renders(chromium),
        )
        chromium.execute_script("arguments[0].focus()", slider)
        slider.send_keys(Keys.ARROW_RIGHT * 60)  # the keyboard moves the focused slider
        wait_for(lambda count=count: renders(chromium) > count, f"a render after moving joint {j + 1}")
        assert chromium.find_element(By.ID, f"value-{j}").text != shown
        wait_for(lambda before=before: prediction.screenshot_as_png != before, f"joint {j + 1} to change the picture")
    assert float(chromium.find_element(By.ID, "server-ms").text) > 0
    assert chromium.find_element(By.ID, "size").text == "32px"
    assert len(chromium.find_elements(By.CSS_SELECTOR, "#references .reference")) == 2, "k = 2 references shown"
    assert chromium.find_element(By.ID, "occlusion-figure").is_displayed()


def test_random_test_state_shows_the_truth_and_the_error(chromium, model_view):
    chromium.get(model_view.url)
    wait_for(lambda: renders(chromium) >= 1, "the first render")
    count = renders(chromium)
    chromium.find_element(By.ID, "random").click()
    wait_for(lambda: renders(chromium) > count, "the test state's render")
    assert chromium.find_element(By.ID, "truth-figure").is_displayed()
    assert re.search(r"mean L1 0\.\d{4}", chromium.find_element(By.ID, "error-caption").text)


def test_tracking_page_scrubber_moves_the_cursor_and_play_advances(chromium, track_view):
    chromium.get(track_view.url)
    wait_for(lambda: chromium.execute_script("return document.body.dataset.frame") == "0", "frame 0")
    plots = chromium.find_elements(By.CSS_SELECTOR, "svg.joint-plot")
    assert len(plots) == JOINTS
    assert all(
        p.find_elements(By.CSS_SELECTOR, "polygon.band") and p.find_elements(By.CSS_SELECTOR, "polyline.truth")
        for p in plots
    )
    cursor = chromium.find_element(By.CSS_SELECTOR, "line.cursor")
    x0, footage0 = float(cursor.get_attribute("x1")), chromium.find_element(By.ID, "footage").get_attribute("src")
    scrubber = chromium.find_element(By.ID, "scrubber")
    chromium.execute_script("arguments[0].focus()", scrubber)
    scrubber.send_keys(Keys.ARROW_RIGHT * 5)
    wait_for(lambda: chromium.execute_script("return document.body.dataset.frame") == "5", "frame 5")
    assert float(cursor.get_attribute("x1")) > x0, "the cursor follows the scrubber"
    assert chromium.find_element(By.ID, "footage").get_attribute("src") != footage0
    weights = chromium.find_element(By.ID, "weights")
    assert weights.is_displayed() and chromium.find_element(By.ID, "outliers").is_displayed()
    assert weights.get_attribute("src").startswith("data:image/jpeg"), "the robust track's pixel weights"
    chromium.find_element(By.ID, "play").click()
    wait_for(lambda: int(chromium.execute_script("return document.body.dataset.frame")) > 7, "play to advance")
    chromium.find_element(By.ID, "play").click()
    assert chromium.find_element(By.ID, "play").text == "Play"


@pytest.fixture(scope="module")
def two_camera_views(two_camera_ring, two_cameras, tmp_path_factory):
    """The model page and the tracking page of the model file of two cameras."""
    store, _ = two_camera_ring
    track = tmp_path_factory.mktemp("two-track") / "track"
    assert main(["track", str(two_cameras[0]), str(store), "--split", "test", "-o", str(track)]) == 0
    views = View(two_cameras[0]), View(track)
    yield views
    assert all(view.stop() == 0 for view in views)


def test_both_pages_show_each_camera_of_a_model_file_of_two(chromium, two_camera_views):
    model_view, track_view = two_camera_views
    chromium.get(model_view.url)
    wait_for(lambda: renders(chromium) >= 1, "the first render")
    picker = chromium.find_element(By.ID, "camera")
    assert picker.is_displayed() and [o.text for o in picker.find_elements(By.TAG_NAME, "option")] == ["cam0", "cam1"]
    assert chromium.find_element(By.ID, "model-name").text == "DECONV"
    first, count = chromium.find_element(By.ID, "prediction").get_attribute("src"), renders(chromium)
    picker.find_element(By.CSS_SELECTOR, "option[value=cam1]").click()
    wait_for(lambda: renders(chromium) > count, "a render of cam1")
    assert chromium.find_element(By.ID, "prediction").get_attribute("src") != first, "cam1's model, its own picture"
    assert len(chromium.find_elements(By.CSS_SELECTOR, "#references .reference")) == 2, "cam1's 2-NN-FLOW"
    chromium.get(track_view.url)
    wait_for(lambda: chromium.execute_script("return document.body.dataset.frame") == "0", "frame 0")
    footage = chromium.find_element(By.ID, "footage").get_attribute("src")
    picker = chromium.find_element(By.ID, "camera")
    picker.find_element(By.CSS_SELECTOR, "option[value=cam1]").click()
    wait_for(lambda: chromium.find_element(By.ID, "footage").get_attribute("src") != footage, "cam1's footage")
    status, body = _get(track_view.url, "/api/frame?i=0&camera=cam7")
    assert status == 400 and b"no camera 'cam7'; the cameras: cam0, cam1" in body


def _get(url, path):
    """A raw GET (the path is sent as written, not normalised)."""
    host, port = re.match(r"http://([\d.]+):(\d+)/", url).groups()
    connection = http.client.HTTPConnection(host, int(port), timeout=30)
    try:
        connection.request("GET", path)
        response = connection.getresponse()
        return response.status, response.read()
    finally:
        connection.close()


@pytest.fixture(scope="module")
def server(runs):
    server = ViewerServer(port=0)
    server.show(open_target(runs["run"]))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()


@pytest.mark.parametrize(
    "path",
    [
        "/../../../../etc/passwd",
        "/%2e%2e/%2e%2e/%2e%2e/etc/passwd",
        "/%2E%2E%2F%2E%2E%2Fetc%2Fpasswd",
        "/etc/passwd",
        "//etc/passwd",
        "/model.js/../../cli.py",
        "/static/model.js",
        "/viewer/static/model.html",
        "/api/../api/info",
        "/api/frame?i=0",
    ],
)
def test_paths_outside_the_routes_are_404_and_the_server_keeps_serving(server, path):
    status, body = _get(server.url, path)
    assert status == 404 and b"root:" not in body and b"import" not in body
    assert _get(server.url, "/api/info")[0] == 200


def test_bad_states_are_400_and_far_ones_are_clamped(server):
    for query in ("x=nan,0,0,0", "x=1,2", "x=a,b,c,d", "", "x=0,0,0,0&test=999999", "x=0,0,0,0&test=one"):
        status, body = _get(server.url, f"/api/render?{query}")
        assert status == 400 and "error" in json.loads(body), query
    status, body = _get(server.url, "/api/render?x=1e9,-1e9,0,0")
    state = json.loads(body)["state_deg"]
    info = json.loads(_get(server.url, "/api/info")[1])
    assert status == 200
    np.testing.assert_allclose(state[:2], [info["joints"][0]["high_deg"], info["joints"][1]["low_deg"]])


def test_several_tabs_at_once(server):
    paths = [f"/api/render?x={d},0,0,0" for d in range(-20, 20, 5)] + ["/", "/model.js", "/api/test"] * 2
    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(lambda p: _get(server.url, p), paths))
    assert all(status == 200 for status, _ in answers)
    states = [json.loads(body)["state_deg"][0] for (_, body), p in zip(answers, paths) if p.startswith("/api/render")]
    assert states == pytest.approx(list(range(-20, 20, 5)), abs=1e-6), "each tab gets its own state"


def test_a_track_folder_holds_the_truth_the_page_plots(runs):
    target = open_target(runs["track"])
    info = target.info()
    assert info["kind"] == "track" and info["video"] is True and len(info["truth_deg"]) == JOINTS
    assert len(target.tiles) == info["frames"] == 30 and target.frame(99)["index"] == 29
    assert info["outliers"] is True and len(target.outlier_tiles) == 30
    frame = target.frame(3)
    assert frame["weights"] != target.frame(20)["weights"] and frame["outliers"] != frame["footage"]
    assert info["frames"] == len(info["times"]) == len(info["mean_deg"][0]) and info["truth_deg"][0][0] is not None


def test_a_model_file_with_footage_is_tracked_then_shown(runs, tmp_path):
    from perceptcore.commands.figures import write_mp4

    video = write_mp4(tmp_path / "clip.mp4", np.full((6, 48, 64, 3), 200, np.uint8), 10.0)
    target = open_target(runs["model"], footage=str(video), progress=False)
    try:
        info = target.info()
        assert info["kind"] == "track" and info["frames"] == 6 and info["video"] and info["truth_deg"] is None
        assert info["outliers"] is False and "weights" not in target.frame(3)
        assert "robot.pcm tracking" in target.description and target.frame(3)["footage"].startswith("data:image/jpeg")
    finally:
        target.close()
    assert not target.folder.exists(), "the temporary run goes when the viewer stops"


@pytest.mark.parametrize(
    ("target", "extra", "message"),
    [
        ("{tmp}", [], "is neither a forward-model run folder"),
        ("{tmp}/missing.pcm", [], "missing.pcm' does not exist"),
        ("{tmp}/notes.txt", [], "is not a perceptcore model file"),
        ("{inverse_only}", [], "has no forward model to show"),
        ("{run}", ["--footage", "{tmp}/notes.txt"], "--footage needs a model file"),
        ("{run}", ["--port", "70000"], r"--port must be in \[0, 65535\]"),
        ("{run}", ["--robust"], "--robust tracks --footage"),
    ],
)
def test_bad_targets_and_options(tmp_path, runs, failing_cli, target, extra, message):
    (tmp_path / "notes.txt").write_text("not a model")
    fill = {"tmp": tmp_path, "inverse_only": runs["inverse_only"], "run": runs["run"]}
    code, err = failing_cli(["view", target.format(**fill), *(e.format(**fill) for e in extra), "--no-browser"])
    assert code == 1 and re.search(message, err), err


def test_a_port_in_use_is_named(runs, failing_cli):
    busy = ViewerServer(port=0)
    try:
        port = busy.server_address[1]
        code, err = failing_cli(["view", str(runs["run"]), "--no-browser", "--port", str(port)])
        assert code == 1 and f"port {port} on 127.0.0.1 is in use; pick another with --port" in err
    finally:
        busy.server_close()
