"""The pictures and videos perceptcore writes: labelled grids; H.264 that browsers play, frames at their times; GIFs."""

import time

import av
import numpy as np
import pytest
from PIL import Image, ImageSequence

from perceptcore.commands.figures import write_gif, write_mp4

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


def test_gif_loops_every_frame_at_the_frame_rate_in_one_palette(tmp_path):
    # Smooth frames (a moving gradient): what a rendered robot video looks like to a palette.
    y, x = np.mgrid[0:24, 0:40]
    frames = np.stack([np.stack([x * 5 + t * 4, y * 10, (x + y + t) * 3], -1) for t in range(12)]).astype(np.uint8)
    frames[:, :, :8] = frames[0, :, :8]  # a still part of the scene
    path = write_gif(tmp_path / "clip.gif", frames, FPS)
    with Image.open(path) as gif:
        assert gif.format == "GIF" and gif.n_frames == 12 and gif.info["loop"] == 0
        durations, decoded = [], []
        for frame in ImageSequence.Iterator(gif):
            durations.append(frame.info["duration"])
            decoded.append(np.asarray(frame.convert("RGB")))
    decoded = np.stack(decoded)
    assert durations == [70] * 12, "15 fps in hundredths of a second"
    assert (decoded[:, :, :8] == decoded[0, :, :8]).all(), "what stands still keeps its colours"
    error = np.abs(decoded.astype(int) - frames).mean()
    assert error < 4, f"mean colour error {error:.2f} of 255"
    with pytest.raises(ValueError, match="at least one frame"):
        write_gif(tmp_path / "none.gif", frames[:0], FPS)
    assert not (tmp_path / "none.gif").exists()


def test_a_long_label_widens_the_grids_margin_to_fit():
    from perceptcore.commands.figures import labelled_grid

    images = np.full((2, 16, 16, 3), 128, np.uint8)
    short = labelled_grid([("1-NN", images)])
    long = labelled_grid([("1-NN", images), ("a label far longer than the usual margin", images)])
    strip = 2 * 18
    assert short.shape[1] == 110 + strip and long.shape[1] > 110 + strip
    margin = long[18:, : long.shape[1] - strip]
    inked = np.nonzero((margin < 128).any(axis=(0, 2)))[0]
    assert inked.max() < margin.shape[1] - 2  # the text ends inside the white margin
