"""The examples in the public API's docstrings run and print what they say. ``model_path`` is
the model file that :class:`perceptcore.PerceptModel`'s example saves."""

import doctest
import importlib

import pytest

import perceptcore.modelfile

MODULES = [
    "perceptcore.ops",
    "perceptcore.data.store",
    "perceptcore.settings",
    "perceptcore.tracking.filters",
    "perceptcore.modelfile",
    "perceptcore.tracker",
    "perceptcore.data.sim",
    "perceptcore.data.video",
    "perceptcore.data.rosbag",
    "perceptcore.data.lerobot",
    "perceptcore.data.shards",
]
FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


@pytest.fixture(scope="module")
def model_path():
    """Runs PerceptModel's example and returns the path it saved."""
    example = doctest.DocTestFinder().find(perceptcore.modelfile.PerceptModel, "PerceptModel")[0]
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    runner.run(example, clear_globs=False)
    assert runner.failures == 0
    return example.globs["path"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name, model_path):
    module = importlib.import_module(name)
    results = doctest.testmod(module, extraglobs={"model_path": model_path}, optionflags=FLAGS)
    assert results.attempted > 0, f"{name} has no example"
    assert results.failed == 0
