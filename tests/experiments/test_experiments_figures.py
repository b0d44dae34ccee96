"""The videos perceptcore writes: H.264 that browsers play, frames at their times."""

import time

import av
import numpy as np

from perceptcore.experiments.figures import write_mp4

FPS = 15.0


def _frames(count=12, height=21, width=33):
    rng = np.random.default_rng(0)
    return (rng.random((count, height, width, 3)) * 255).astype(np.uint8)


def test_mp4_is_h264_with_frames_at_their_times(tmp_path):
    path = write_mp4(tmp_path / "clip.mp4", _frames(), FPS)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264" and stream.codec_context.pix_fmt == "yuv420p"
        assert (stream.width, stream.height) == (34, 22), "odd sides are padded to even ones"
        times = [float(frame.pts * frame.time_base) for frame in container.decode(stream)]
    np.testing.assert_allclose(times, np.arange(12) / FPS, atol=1e-6)
    data = path.read_bytes()
    assert 0 <= data.find(b"moov") < data.find(b"mdat"), "the index comes first (faststart)"


def test_mp4_plays_in_chromium(tmp_path, chromium):
    write_mp4(tmp_path / "clip.mp4", _frames(), FPS)
    page = tmp_path / "page.html"
    page.write_text('<video id="v" src="clip.mp4" preload="auto" muted></video>')
    chromium.get(page.as_uri())
    state = None
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        state = chromium.execute_script(
            "const v = document.getElementById('v');"
            "return {ready: v.readyState, duration: v.duration, error: v.error && v.error.code, width: v.videoWidth};"
        )
        if state["ready"] >= 2 or state["error"]:
            break
        time.sleep(0.1)
    assert state["error"] is None and state["ready"] >= 2, state
    assert abs(state["duration"] - 12 / FPS) < 1e-3 and state["width"] == 34, state
