import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from perceptcore.cli import main


def test_generate_info_preview(tmp_path, capsys):
    out = tmp_path / "d.h5"
    assert main(["data", "generate", "--scene", "arm4", "--occluder", "--n", "5", "--size", "16", "-o", str(out)]) == 0
    assert "5 frames in" in capsys.readouterr().out
    assert main(["data", "info", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 5 and summary["source"]["occluder"] is True
    assert main(["data", "info", str(out)]) == 0
    assert "joint lbr_iiwa_joint_1" in capsys.readouterr().out
    png = tmp_path / "grid.png"
    assert main(["data", "preview", str(out), "--count", "5", "-o", str(png)]) == 0
    sheet = cv2.imread(str(png))
    # 16 px frames are enlarged 8x; each tile is the frame and its mask overlay, with a border.
    assert sheet.shape == (2 * 18 * 8, 4 * 34 * 8, 3)
    assert np.ptp(sheet) > 100


def test_console_script_and_exit_status(tmp_path):
    script = Path(sys.executable).with_name("perceptcore")
    assert script.exists(), "pip install . puts the perceptcore console script beside python"
    done = subprocess.run([str(script), "data", "info", str(tmp_path / "none.h5")], capture_output=True, text=True)
    assert done.returncode == 1 and done.stderr.startswith("perceptcore: error: dataset")
    assert "Traceback" not in done.stderr
    usage = subprocess.run(
        [str(script), "data", "generate", "--scene", "moon", "-o", "x.h5"], capture_output=True, text=True
    )
    assert usage.returncode == 2 and "invalid choice: 'moon'" in usage.stderr


def test_output_folder_must_exist(tmp_path, capsys):
    assert main(["data", "generate", "--n", "2", "--size", "16", "-o", str(tmp_path / "no" / "d.h5")]) == 1
    assert "output folder" in capsys.readouterr().err


def test_preview_of_a_corrupt_file(tmp_path, capsys, leftovers):
    (tmp_path / "bad.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(100))
    assert main(["data", "preview", str(tmp_path / "bad.h5"), "-o", str(tmp_path / "p.png")]) == 1
    assert "not a readable HDF5 file" in capsys.readouterr().err
    assert leftovers(tmp_path) == ["bad.h5"]


def test_generate_rejects_a_supersample_out_of_range(tmp_path, error_line, leftovers):
    assert (
        main(["data", "generate", "--n", "2", "--size", "16", "--supersample", "9", "-o", str(tmp_path / "d.h5")]) == 1
    )
    assert "--supersample must be in [1, 8], got 9" in error_line()
    assert leftovers(tmp_path) == []
