"""docs/api.md is generated from the code's docstrings and settings: it must be what the
generator writes from the code as it is now."""

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "api_reference.py"


def test_api_reference_is_up_to_date():
    spec = importlib.util.spec_from_file_location("api_reference", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    text = module.render()
    assert "### `perceptcore.load(" in text and "| `minutes` | `float \\| None` | `None` |" in text
    assert module.PAGE.read_text() == text, "docs/api.md is out of date: run python scripts/api_reference.py"
