"""The package as installed: its public surface and the C++/torch boundary."""

import subprocess
import sys
from pathlib import Path

import perceptcore
from perceptcore import _core


def test_public_api():
    assert set(perceptcore.__all__) == {
        "Estimate",
        "NeighborIndex",
        "PerceptModel",
        "Tracker",
        "kalman_update",
        "load",
        "warp",
        "warp_jvp",
        "__version__",
    }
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


def test_a_first_kernel_call_does_not_import_torch_dynamo():
    # torch.library.custom_op's kernels import torch._dynamo (one to two seconds) at their first
    # call; the operators, defined through torch.library.Library, run without it, gradients too.
    code = """
import sys, torch, perceptcore
image, flow = torch.rand(1, 3, 8, 8), torch.zeros(1, 2, 8, 8, requires_grad=True)
perceptcore.warp(image, flow).sum().backward()
perceptcore.warp_jvp(image, flow.detach(), torch.ones(2, 1, 2, 8, 8))
perceptcore.NeighborIndex(torch.rand(50, 3), torch.arange(50) // 5).query(torch.rand(4, 3), 2)
f64 = torch.float64
perceptcore.kalman_update(torch.zeros(2, dtype=f64), torch.eye(2, dtype=f64), torch.ones(6, 2, dtype=f64),
                          torch.ones(6, dtype=f64), torch.zeros(6, 0, dtype=f64), torch.zeros(0, dtype=f64), 1.0)
print("torch._dynamo" in sys.modules, flow.grad is not None)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["False", "True"]


def test_kernels_run_in_a_forked_child():
    # The parent's OpenMP team does not survive fork(); the child must fall back to threads of
    # its own rather than wait for it forever.
    code = """
import os, torch, perceptcore
x = torch.rand(256, 256); (x @ x).sum()
image, flow = torch.rand(4, 3, 32, 32), torch.randn(4, 2, 32, 32)
expected = perceptcore.warp(image, flow)
pid = os.fork()
if pid == 0:
    ok = torch.equal(perceptcore.warp(image, flow), expected)
    index = perceptcore.NeighborIndex(torch.rand(500, 4), torch.arange(500))
    ok = ok and index.query(torch.rand(64, 4), 3)[0].shape == (64, 3)
    os._exit(0 if ok else 1)
_, status = os.waitpid(pid, 0)
print(os.waitstatus_to_exitcode(status))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "0"


def test_results_do_not_depend_on_the_thread_count():
    import torch

    image, flow = torch.rand(8, 3, 40, 40), torch.randn(8, 2, 40, 40) * 3
    states, queries = torch.rand(3000, 4), torch.rand(300, 4)
    index = perceptcore.NeighborIndex(states, torch.arange(3000) // 7)
    before = torch.get_num_threads()
    results = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            results.append((perceptcore.warp(image, flow), *index.query(queries, 5)))
    finally:
        torch.set_num_threads(before)
    for a, b in zip(*results):
        assert torch.equal(a, b)
