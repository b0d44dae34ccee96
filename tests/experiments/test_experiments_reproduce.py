"""``perceptcore reproduce --preset tiny`` end to end, its stage cache, and its reports."""

import json
import re
import shutil

import pytest

from perceptcore.cli import main


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "out"
    assert main(["reproduce", "--preset", "tiny", "--device", "cpu", "-o", str(out)]) == 0
    return out


def test_report_has_every_table_and_image(reproduced):
    md = (reproduced / "report.md").read_text()
    for heading in (
        "Table I",
        "Table II",
        "Inverse model",
        "Tracking",
        "Occlusion detection",
        "Time per stage",
        "Versions and hardware",
    ):
        assert f"## {heading}" in md
    for model in ("5-NN-FLOW", "2-NN-FLOW", "1-NN-FLOW", "DECONV", "GAN", "1-NN"):
        assert md.count(f"| {model} |") == 2, "a row in each of Tables I and II"
    assert "| 0.00183 | 0.0191 |" in md, "the paper's 1-NN-FLOW beside ours"
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert len(images) >= 6 and all((reproduced / name).is_file() for name in images)
    html = (reproduced / "report.html").read_text()
    assert html.count("data:image/png;base64,") == len(images), "every image inlined: the HTML stands alone"
    assert html.count("<table>") == md.count("|---|")
    records = [json.loads(p.read_text()) for p in (reproduced / "stages").rglob("stage.json")]
    assert len(records) == 32 and all(r["seconds"] >= 0 for r in records)


def test_a_rerun_redoes_only_what_changed(reproduced, capsys):
    capsys.readouterr()
    assert main(["reproduce", "--preset", "tiny", "--device", "cpu", "-o", str(reproduced)]) == 0
    assert "(1 stages run, 31 cached)" in capsys.readouterr().out, "only the report is rewritten"
    shutil.rmtree(reproduced / "stages" / "occlusion")  # as after an interruption
    assert main(["reproduce", "--preset", "tiny", "--device", "cpu", "-o", str(reproduced)]) == 0
    out = capsys.readouterr().out
    assert "occlusion: running" in out and "track: cached" in out and "(2 stages run, 30 cached)" in out


def test_stages_left_out_must_be_done(reproduced, tmp_path, error_line):
    shutil.rmtree(reproduced / "stages" / "video")
    assert main(["reproduce", "--preset", "tiny", "--device", "cpu", "--stages", "report", "-o", str(reproduced)]) == 1
    assert "stage video is not done with this configuration" in error_line()
    assert main(["reproduce", "--preset", "tiny", "--stages", "plots", "-o", str(tmp_path / "r")]) == 1
    assert "unknown stage 'plots'" in error_line()
