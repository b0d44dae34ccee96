"""Splits held in memory or streamed from the store (training.frames): the same frames in the
same batches, so the same training."""

from __future__ import annotations

import pytest
import torch

from perceptcore import data
from perceptcore.models import ReferenceSet
from perceptcore.models.config import TrainOptions
from perceptcore.settings import SettingError, memory_bytes
from perceptcore.training.forward import ForwardSettings, train_forward
from perceptcore.training.frames import Split, StoreFrames
from perceptcore.training.inverse import InverseSettings, train_inverse


def test_a_streamed_split_reads_the_frames_an_in_memory_one_holds(tiny_arm4):
    held = Split(tiny_arm4, "train,reference")
    streamed = Split(tiny_arm4, "train,reference", memory=1000)
    assert not held.streamed and streamed.streamed and isinstance(streamed.images, StoreFrames)
    assert streamed.images.shape == tuple(held.images.shape) and len(streamed) == len(held)
    rows = torch.tensor([len(held) - 1, 0, 5, len(held) // 2, 5])  # both parts, out of order, repeated
    assert torch.equal(streamed.images[rows], held.images[rows])
    streamed.prefetch(rows)
    assert torch.equal(streamed.targets(rows, torch.device("cpu")), held.targets(rows, torch.device("cpu")))
    assert torch.equal(streamed.mean_image(), held.mean_image())
    limited = Split(tiny_arm4, "train", limit=7, memory=1000)
    assert torch.equal(limited.images[torch.arange(7)], Split(tiny_arm4, "train", limit=7).images)


@pytest.mark.parametrize("model", ["inverse", "deconv", "knnflow"])
def test_training_from_the_store_equals_training_in_memory(tmp_path, tiny_arm4, model):
    weights = {}
    for memory in ("auto", "4K"):
        options = TrainOptions(epochs=1, batch_size=16, device="cpu", progress=False, frame_memory=memory)
        run = tmp_path / memory
        if model == "inverse":
            config = train_inverse(run, InverseSettings(), data=tiny_arm4, options=options)
        else:
            config = train_forward(run, ForwardSettings(model, k=2), data=tiny_arm4, options=options)
        weights[memory] = (torch.load(run / "weights.pt", weights_only=True), config.history[-1]["train_loss"])
    (a, loss_a), (b, loss_b) = weights.values()
    assert loss_a == loss_b
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_reference_set_read_from_the_store_gives_the_images_one_in_memory_holds(tiny_arm4):
    references = data.open(tiny_arm4, split="reference")
    held, paged = ReferenceSet.from_dataset(references), ReferenceSet.from_dataset(references, memory=1000)
    assert not held.paged and paged.paged
    indices = held.neighbours(held.states[:5] + 0.01, 2)
    for a, b in zip(held.gather(indices, torch.device("cpu")), paged.gather(indices, torch.device("cpu"))):
        assert torch.equal(a, b)


@pytest.mark.parametrize(("text", "expected"), [("512M", 512 << 20), ("2G", 2 << 30), ("1.5g", 3 << 29), ("100", 100)])
def test_memory_sizes(text, expected):
    assert memory_bytes(text) == expected


def test_a_memory_size_that_is_no_size_is_refused(tmp_path, tiny_arm4, failing_cli, leftovers):
    with pytest.raises(SettingError, match="must be auto or a size"):
        TrainOptions(frame_memory="lots")
    assert memory_bytes("auto") > 0
    code, err = failing_cli(
        ["train", "inverse", "--data", str(tiny_arm4), "--frame-memory", "lots", "-o", str(tmp_path / "run")]
    )
    assert code == 1 and "--frame-memory must be auto or a size such as 512M or 2G, got 'lots'" in err
    assert leftovers(tmp_path) == []
