"""Output folders that commands own: they rewrite only what they wrote, and refuse a folder with
a user's files in it unless told to, even then touching none of them."""

import json

import pytest

from perceptcore._io import OWNER_FILE, OwnedFolder
from perceptcore.cli import main


def user_folder(tmp_path):
    folder = tmp_path / "out"
    (folder / "notes").mkdir(parents=True)
    (folder / "notes" / "n.txt").write_text("mine")
    (folder / "report.md").write_text("my report")
    return folder


def test_a_folder_with_other_files_is_refused(tmp_path):
    folder = user_folder(tmp_path)
    with pytest.raises(FileExistsError, match="not empty and was not made by perceptcore demo"):
        OwnedFolder(folder, "demo", ["report.md", "data/a.h5"])
    with pytest.raises(FileExistsError, match="report.md' exists and was not written by perceptcore demo"):
        OwnedFolder(folder, "demo", ["report.md", "data/a.h5"], force=True)
    (folder / "report.md").unlink()
    owned = OwnedFolder(folder, "demo", ["report.md", "data/a.h5"], force=True)
    (folder / "data").mkdir()
    (folder / "data" / "a.h5").write_text("demo's")
    (folder / "report.md").write_text("demo's")
    owned.clear()
    assert sorted(p.name for p in folder.iterdir()) == [OWNER_FILE, "notes"]
    assert (folder / "notes" / "n.txt").read_text() == "mine"
    assert json.loads((folder / OWNER_FILE).read_text())["command"] == "demo"


def test_a_command_runs_again_in_its_own_folder_but_not_in_anothers(tmp_path):
    folder = tmp_path / "out"
    OwnedFolder(folder, "reproduce", ["stages", "report.md"])
    (folder / "report.md").write_text("reproduce's")
    (folder / "keep.txt").write_text("the user's")
    OwnedFolder(folder, "reproduce", ["stages", "report.md"]).clear()
    assert sorted(p.name for p in folder.iterdir()) == [OWNER_FILE, "keep.txt"]
    with pytest.raises(FileExistsError, match="not made by perceptcore demo"):
        OwnedFolder(folder, "demo", ["report.md"])


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ([], "not made by perceptcore demo"),
        (["--force"], "report.md' exists and was not written"),
        (["--frames", "5"], "--frames must be >= 100"),
    ],
)
def test_demo_leaves_a_users_files_alone(tmp_path, error_line, extra, message):
    folder = user_folder(tmp_path)
    assert main(["demo", "-o", str(folder), *extra]) == 1
    assert message in error_line()
    assert sorted(p.name for p in folder.iterdir()) == ["notes", "report.md"]
    assert (folder / "report.md").read_text() == "my report"
