"""The package as installed: its public surface and the C++/torch boundary."""

import subprocess
import sys
from pathlib import Path

import perceptcore
from perceptcore import _core


def test_public_api():
    assert set(perceptcore.__all__) == {"NeighborIndex", "kalman_update", "warp", "__version__"}
    assert perceptcore.__version__ == "0.1.0"
    for name in perceptcore.__all__:
        assert getattr(perceptcore, name) is not None


def test_extension_does_not_link_torch():
    library = Path(_core.__file__)
    linked = subprocess.run(["ldd", str(library)], capture_output=True, text=True, check=True).stdout
    assert "libtorch" not in linked and "libc10" not in linked
    assert b"at::Tensor" not in library.read_bytes()


def test_core_imports_without_torch():
    # Only perceptcore.ops and the package __init__ import torch; _core stands alone.
    code = (
        "import importlib.util, sys; "
        f"spec = importlib.util.spec_from_file_location('perceptcore._core', {str(_core.__file__)!r}); "
        "m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m); "
        "assert 'torch' not in sys.modules; print(m.NeighborIndex.__name__)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "NeighborIndex"
