"""Models of one camera of a store of several: trained, evaluated, exported and tracked on that
camera's frames, and refused where two models saw through different cameras."""

import json

import h5py
import numpy as np
import pytest

from perceptcore import data, load
from perceptcore.cli import main
from perceptcore.data import sim
from perceptcore.models import load_model


@pytest.fixture(scope="module")
def ring(tmp_path_factory):
    """arm4 seen by two cameras, 32 px, 160 uniform states and a smooth val trajectory's worth."""
    folder = tmp_path_factory.mktemp("ring")
    store = sim.generate(
        folder / "ring.h5",
        n=160,
        image_size=32,
        cameras=2,
        seed=5,
        progress=False,
        splits="reference=0.4,train=0.4,val=0.1,test=0.1",
    )
    runs = {}
    for name, args in {
        "inverse": ["inverse", "--epochs", "2", "--camera", "cam1"],
        "knn": ["forward", "--model", "knnflow", "--k", "2", "--epochs", "1", "--camera", "cam1"],
        "deconv0": ["forward", "--model", "deconv", "--epochs", "1"],
    }.items():
        runs[name] = folder / name
        argv = ["train", *args[:1], "--data", str(store), "--batch-size", "16", "--device", "cpu", *args[1:]]
        assert main([*argv, "-o", str(runs[name])]) == 0
    return store, runs


def test_a_run_learns_its_camera_and_reads_that_cameras_references(ring):
    store, runs = ring
    assert json.loads((runs["knn"] / "config.json").read_text())["camera"] == "cam1"
    assert json.loads((runs["deconv0"] / "config.json").read_text())["camera"] is None
    knn = load_model(runs["knn"]).model
    references = data.open(store, split="reference", camera="cam1")
    assert np.array_equal(np.asarray(knn.references.images), references.images(range(len(references))).numpy())


def test_the_model_file_and_the_tracker_see_through_the_runs_camera(ring, tmp_path, capsys):
    store, runs = ring
    model_file = tmp_path / "cam1.pcm"
    assert (
        main(["export", "--forward", str(runs["knn"]), "--inverse", str(runs["inverse"]), "-o", str(model_file)]) == 0
    )
    assert load(model_file).camera == "cam1"
    with h5py.File(model_file, "r") as f:
        assert json.loads(f.attrs["metadata"])["camera"] == "cam1"
    out = tmp_path / "track"
    assert main(["track", str(model_file), str(store), "--split", "test", "--no-video", "-o", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["source"]["camera"] == "cam1" and summary["frames"] == 16
    assert main(["eval", "inverse", str(runs["inverse"]), "--data", str(store), "-o", str(tmp_path / "e")]) == 0
    capsys.readouterr()


def test_models_of_different_cameras_are_refused_together(ring, tmp_path, error_line):
    store, runs = ring
    out = tmp_path / "mixed.pcm"
    assert main(["export", "--forward", str(runs["deconv0"]), "--inverse", str(runs["inverse"]), "-o", str(out)]) == 1
    assert "learnt camera cam1, the forward run the first" in error_line()
    assert not out.exists()
    argv = ["eval", "forward", str(runs["knn"]), str(runs["deconv0"]), "--data", str(store), "-o", str(tmp_path / "f")]
    assert main(argv) == 1
    assert "the runs learnt different cameras" in error_line()
    argv = ["train", "inverse", "--data", str(store), "--camera", "cam7", "--epochs", "1", "-o", str(tmp_path / "r")]
    assert main(argv) == 1
    assert "has no camera 'cam7'; it has cam0, cam1" in error_line()
