"""``perceptcore demo`` with a tiny override: everything it names exists, and it starts over."""

import json
import re

import cv2

from perceptcore.cli import main


def test_demo_writes_its_report_and_figures(tmp_path, capsys):
    out = tmp_path / "demo"
    args = [
        "demo",
        "-o",
        str(out),
        "--frames",
        "240",
        "--size",
        "32",
        "--minutes",
        "0.05",
        "--track-frames",
        "12",
        "--workers",
        "1",
    ]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "was estimated as" in printed and f"wrote {out}/report.md" in printed
    report = (out / "report.md").read_text()
    for table in ("| inverse RMSE |", "| stage | seconds |", "| total |"):
        assert table in report
    linked = re.findall(r"\]\(([^)]+)\)", report)
    assert len(linked) >= 5
    for name in linked:
        assert (out / name).is_file(), name
    for png in ("demo_prediction_strip.png", "demo_track/tracking.png", "demo_eval/grid.png"):
        assert cv2.imread(str(out / png)) is not None
    summary = json.loads((out / "demo_track" / "summary.json").read_text())
    assert summary["method"] == "hybrid" and summary["frames"] == 12 and summary["source"]["width"] == 128
    assert summary["model"] == str((out / "demo_robot.pcm").resolve()) and len(summary["rmse_deg"]) == 4
    assert "± " in report, "the estimates are shown with their sigma"
    video = cv2.VideoCapture(str(out / "demo_prediction.mp4"))
    ok, frame = video.read()
    assert ok and frame.shape == (32, 64, 3), "simulator and prediction side by side"
    (out / "keep.txt").write_text("not the demo's")
    assert main(args) == 0, "a second run replaces the first"
    assert (out / "keep.txt").is_file() and sorted(p.name for p in (out / "runs").iterdir()) == [
        "demo_1nnflow",
        "demo_inverse",
    ]
