"""The examples in the public API's docstrings run and print what they say."""

import doctest
import importlib

import pytest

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
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    results = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert results.attempted > 0, f"{name} has no example"
    assert results.failed == 0
