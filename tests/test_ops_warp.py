"""perceptcore.warp against grid_sample, an independent NumPy bilinear, and its own derivatives."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import perceptcore
from perceptcore import _pure_torch
from perceptcore.ops import _warp_bilinear, _warp_bilinear_backward, _warp_bilinear_jvp

PADDINGS = ["border", "zeros"]


def sample_inputs(dtype=torch.float64, requires_grad=False):
    """(image, flow) pairs over shapes, flow scales and edge cases, shared by the tests below."""
    cases = []
    for B, C, H, W, scale in [
        (1, 1, 2, 2, 1.0),
        (2, 3, 9, 11, 3.0),
        (1, 2, 5, 37, 6.0),
        (3, 1, 17, 16, 0.3),
        (1, 3, 33, 70, 2.0),  # W not a multiple of the 16-lane vector width
        (2, 4, 16, 16, 40.0),  # most samples far outside the image
        (1, 6, 12, 20, 4.0),  # channels in a group of four and a part group
    ]:
        image = torch.rand(B, C, H, W, dtype=dtype)
        flow = torch.randn(B, 2, H, W, dtype=dtype) * scale
        cases.append((image.requires_grad_(requires_grad), flow.requires_grad_(requires_grad)))
    return cases


def flow_to_grid(flow):
    _, _, H, W = flow.shape
    ys, xs = torch.meshgrid(torch.arange(H, dtype=flow.dtype), torch.arange(W, dtype=flow.dtype), indexing="ij")
    return torch.stack([(xs + flow[:, 0]) * 2 / (W - 1) - 1, (ys + flow[:, 1]) * 2 / (H - 1) - 1], -1)


def reference_warp(image, flow, padding):
    """Bilinear sampling written pixel by pixel in NumPy float64, from the definition."""
    image = image.detach().double().numpy()
    flow = flow.detach().double().numpy()
    B, C, H, W = image.shape
    out = np.zeros_like(image)
    for b in range(B):
        for y in range(H):
            for x in range(W):
                sx, sy = x + flow[b, 0, y, x], y + flow[b, 1, y, x]
                if not (np.isfinite(sx) and np.isfinite(sy)):
                    out[b, :, y, x] = np.nan
                    continue
                if padding == "border":
                    sx, sy = min(max(sx, 0.0), W - 1.0), min(max(sy, 0.0), H - 1.0)
                x0, y0 = int(np.floor(sx)), int(np.floor(sy))
                tx, ty = sx - x0, sy - y0
                for cx, cy, w in (
                    (x0, y0, (1 - tx) * (1 - ty)),
                    (x0 + 1, y0, tx * (1 - ty)),
                    (x0, y0 + 1, (1 - tx) * ty),
                    (x0 + 1, y0 + 1, tx * ty),
                ):
                    if 0 <= cx < W and 0 <= cy < H:
                        out[b, :, y, x] += w * image[b, :, cy, cx]
    return out


@pytest.mark.parametrize("padding", PADDINGS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matches_grid_sample(padding, dtype):
    for image, flow in sample_inputs(dtype):
        ours = perceptcore.warp(image, flow, padding)
        theirs = F.grid_sample(image, flow_to_grid(flow), align_corners=True, padding_mode=padding)
        tol = 1e-4 if dtype == torch.float32 else 1e-10
        torch.testing.assert_close(ours, theirs, atol=tol, rtol=0)


@pytest.mark.parametrize("padding", PADDINGS)
def test_gradients_match_grid_sample(padding):
    for image, flow in sample_inputs(torch.float64, requires_grad=True):
        grad_out = torch.randn_like(image)
        ours = torch.autograd.grad(perceptcore.warp(image, flow, padding), (image, flow), grad_out)
        out = F.grid_sample(image, flow_to_grid(flow), align_corners=True, padding_mode=padding)
        theirs = torch.autograd.grad(out, (image, flow), grad_out)
        for a, b in zip(ours, theirs):
            torch.testing.assert_close(a, b, atol=1e-9, rtol=0)


@pytest.mark.parametrize("padding", PADDINGS)
def test_matches_numpy_reference_including_non_finite_flow(padding):
    for image, flow in sample_inputs(torch.float32)[:4]:
        flow[0, 0, 0, 0] = float("nan")
        flow[0, 1, -1, -1] = float("inf")
        ours = perceptcore.warp(image, flow, padding).double().numpy()
        np.testing.assert_allclose(ours, reference_warp(image, flow, padding), atol=2e-5, rtol=0)
        assert np.isnan(ours[0, :, 0, 0]).all() and np.isnan(ours[0, :, -1, -1]).all()


@pytest.mark.parametrize("padding", PADDINGS)
def test_float32_kernels_match_float64(padding):
    for image, flow in sample_inputs(torch.float64):
        grad_out = torch.randn_like(image)
        results = {}
        for dtype in (torch.float32, torch.float64):
            i = image.to(dtype).requires_grad_()
            f = flow.to(dtype).requires_grad_()
            out = perceptcore.warp(i, f, padding)
            results[dtype] = (out, *torch.autograd.grad(out, (i, f), grad_out.to(dtype)))
        for a, b in zip(results[torch.float32], results[torch.float64]):
            torch.testing.assert_close(a.double(), b, atol=5e-4, rtol=1e-4)


@pytest.mark.parametrize("padding", PADDINGS)
def test_pure_torch_path_matches_cpp(padding):
    for image, flow in sample_inputs(torch.float64, requires_grad=True):
        ours = perceptcore.warp(image, flow, padding)
        torch_path = _pure_torch.warp_bilinear(image, flow, padding)
        torch.testing.assert_close(ours, torch_path, atol=1e-12, rtol=0)
        grad_out = torch.randn_like(ours)
        for a, b in zip(
            torch.autograd.grad(ours, (image, flow), grad_out), torch.autograd.grad(torch_path, (image, flow), grad_out)
        ):
            torch.testing.assert_close(a, b, atol=1e-10, rtol=0)


def test_samples_on_the_border_edge_have_no_clamp_gradient_on_either_path():
    # Sample positions exactly on the image's edge: with border padding the clamp's gradient is
    # zero there, as in grid_sample, on the C++ kernels and on the pure-torch (CUDA) path alike.
    H, W = 5, 6
    image = torch.rand(1, 2, H, W, dtype=torch.float64)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    flow = torch.stack([torch.where(xs < 3, -xs, W - 1 - xs), torch.where(ys < 2, -ys, H - 1 - ys)])[None]
    grads = []
    for warp in (perceptcore.warp, _pure_torch.warp_bilinear):
        f = flow.clone().requires_grad_()
        grads.append(torch.autograd.grad(warp(image, f, "border").sum(), f)[0])
    assert torch.equal(grads[0], torch.zeros_like(flow))
    torch.testing.assert_close(grads[1], grads[0], atol=0, rtol=0)


@pytest.mark.parametrize("padding", PADDINGS)
def test_samples_a_hair_outside_the_image_have_the_outer_cells_gradient(padding):
    # x + flow = -1e-8 rounds to an integer when 2 is added in float32 (the kernels' floor
    # without libm); the kernels must still take floor = -1, as float64 does.
    image = torch.rand(1, 2, 4, 5, dtype=torch.float64)
    flow = torch.zeros(1, 2, 4, 5, dtype=torch.float64)
    flow[:, 0, :, 0] = flow[:, 1, 0, :] = -1e-8
    grads = []
    for dtype in (torch.float32, torch.float64):
        f = flow.to(dtype).requires_grad_()
        grads.append(torch.autograd.grad(perceptcore.warp(image.to(dtype), f, padding).sum(), f)[0])
    torch.testing.assert_close(grads[0].double(), grads[1], atol=1e-5, rtol=0)


def test_one_pixel_wide_image_takes_torch_path():
    image = torch.rand(1, 2, 1, 5, dtype=torch.float64)
    flow = torch.randn(1, 2, 1, 5, dtype=torch.float64)
    np.testing.assert_allclose(perceptcore.warp(image, flow).numpy(), reference_warp(image, flow, "border"), atol=1e-12)


@pytest.mark.parametrize("channels, size", [(3, 800), (5, 1500)])
def test_large_images_match_pure_torch(channels, size):
    # The intrinsics kernels copy the image interleaved, four channels to 16 bytes a pixel: per
    # thread for the call only above 8 MiB (3 x 800 x 800: 10 MB), and not at all above 64 MiB
    # (5 x 1500 x 1500, two groups of four: 72 MB), where the portable kernels take over.
    # Compared in float32 with the pure-torch path, which rounds the sample positions alike (far
    # from the origin, float32 and float64 floor a few of them differently, and the flow's
    # gradient jumps there).
    torch.manual_seed(0)
    image = torch.rand(1, channels, size, size)
    flow = torch.randn(1, 2, size, size) * 3
    results = []
    for warp in (perceptcore.warp, _pure_torch.warp_bilinear):
        i, f = image.clone().requires_grad_(), flow.clone().requires_grad_()
        out = warp(i, f, "border")
        results.append((out, *torch.autograd.grad(out, (i, f), torch.ones_like(out))))
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-5)


def test_zero_flow_is_identity():
    image = torch.rand(2, 3, 8, 9)
    assert torch.equal(perceptcore.warp(image, torch.zeros(2, 2, 8, 9)), image)


@pytest.mark.parametrize("padding", PADDINGS)
def test_gradcheck_reverse_and_forward_mode(padding):
    # The whole Jacobian on the three smallest cases; on the fourth (2448 inputs, 20 s of the
    # whole check) a random projection of it (gradcheck's fast mode).
    for case, (image, flow) in enumerate(sample_inputs(torch.float64, requires_grad=True)[:4]):
        assert torch.autograd.gradcheck(
            lambda i, f: perceptcore.warp(i, f, padding), (image, flow), check_forward_ad=True, fast_mode=case == 3
        )


@pytest.mark.parametrize("padding", PADDINGS)
def test_jacfwd_agrees_with_jacrev(padding):
    image, flow = sample_inputs(torch.float64)[1]

    def fn(i, f):
        return perceptcore.warp(i, f, padding)

    forward = torch.func.jacfwd(fn, argnums=(0, 1))(image, flow)
    reverse = torch.func.jacrev(fn, argnums=(0, 1))(image, flow)
    for a, b in zip(forward, reverse):
        assert a.abs().max() > 0  # forward mode must not give silent zeros
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)


@pytest.mark.parametrize("padding", PADDINGS)
def test_float32_flow_tangents_match_float64(padding):
    # jacfwd along the flow alone (the EKF's case) takes the float32 kernel for flow tangents.
    for image, flow in sample_inputs(torch.float64):
        flow[0, 0, 0, 0] = float("nan")
        tangents = torch.randn(5, *flow.shape, dtype=torch.float64)
        results = []
        for dtype in (torch.float32, torch.float64):
            i, f = image.to(dtype), flow.to(dtype)
            jvp = torch.func.vmap(
                lambda t, i=i, f=f: torch.func.jvp(lambda v: perceptcore.warp(i, v, padding), (f,), (t,))[1]
            )
            results.append(jvp(tangents.to(dtype)))
        assert torch.equal(results[0].isnan(), results[1].isnan())
        torch.testing.assert_close(results[0].double().nan_to_num(), results[1].nan_to_num(), atol=5e-4, rtol=1e-4)


@pytest.mark.parametrize("padding", PADDINGS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_warp_jvp_matches_vmap_of_jvp(padding, dtype):
    for image, flow in sample_inputs(dtype) + [
        (torch.rand(2, 3, 1, 5, dtype=dtype), torch.randn(2, 2, 1, 5, dtype=dtype))
    ]:
        tangents = torch.randn(3, *flow.shape, dtype=dtype)
        along = lambda t, i=image, f0=flow: torch.func.jvp(lambda f: perceptcore.warp(i, f, padding), (f0,), (t,))[1]  # noqa: E731
        expected = torch.func.vmap(along)(tangents)
        out = perceptcore.warp_jvp(image, flow, tangents, padding)
        assert out.shape == (3, *image.shape) and out.dtype == dtype
        assert out.abs().max() > 0
        torch.testing.assert_close(out, expected, atol=0, rtol=0)


@pytest.mark.parametrize(
    ("tangents", "error", "match"),
    [
        (
            torch.zeros(2, 2, 8, 8),
            ValueError,
            r"flow_tangents must have shape \[\*, 1, 2, 8, 8\], got shape \[2, 2, 8, 8\]",
        ),
        (torch.zeros(2, 3, 2, 8, 8), ValueError, r"flow_tangents must have shape \[\*, 1, 2, 8, 8\]"),
        (
            torch.zeros(2, 1, 2, 8, 8, dtype=torch.float64),
            TypeError,
            r"flow_tangents has dtype torch.float64 but image has torch.float32",
        ),
    ],
)
def test_warp_jvp_bad_tangents(tangents, error, match):
    with pytest.raises(error, match=match):
        perceptcore.warp_jvp(torch.rand(1, 3, 8, 8), torch.zeros(1, 2, 8, 8), tangents)


def test_vmap_over_batched_primals_and_of_jacfwd():
    image, flow = sample_inputs(torch.float64)[1]
    images = torch.stack([image, image.flip(-1)])
    flows = torch.stack([flow, -flow])
    out = torch.func.vmap(perceptcore.warp)(images, flows)
    torch.testing.assert_close(out[1], perceptcore.warp(images[1], flows[1]))
    jac = torch.func.vmap(torch.func.jacfwd(lambda f, i: perceptcore.warp(i, f)))(flows, images)
    torch.testing.assert_close(jac[1], torch.func.jacrev(lambda f: perceptcore.warp(images[1], f))(flows[1]))


def test_compile_fullgraph_forward_and_backward():
    torch._dynamo.reset()
    image, flow = (t.float().requires_grad_() for t in sample_inputs()[1])

    def loss(i, f):
        return (perceptcore.warp(i, f) ** 2).sum()

    compiled = torch.compile(loss, fullgraph=True)
    value = compiled(image, flow)
    grads = torch.autograd.grad(value, (image, flow))
    expected = torch.autograd.grad(loss(image, flow), (image, flow))
    torch.testing.assert_close(value, loss(image, flow))
    for a, b in zip(grads, expected):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("padding", PADDINGS)
def test_opcheck(padding):
    for image, flow in sample_inputs(torch.float64)[:3]:
        torch.library.opcheck(_warp_bilinear, (image, flow, padding))
        torch.library.opcheck(_warp_bilinear_backward, (torch.randn_like(image), image, flow, padding))
        tangent = torch.randn(3, *flow.shape, dtype=flow.dtype)
        torch.library.opcheck(_warp_bilinear_jvp, (image, flow, None, tangent, padding))
        torch.library.opcheck(
            _warp_bilinear_jvp, (image, flow, torch.randn(3, *image.shape, dtype=image.dtype), None, padding)
        )
    image, flow = (t.requires_grad_() for t in sample_inputs(torch.float64)[1])
    torch.library.opcheck(_warp_bilinear, (image, flow, padding))


@pytest.mark.parametrize(
    ("image", "flow", "padding", "error", "match"),
    [
        (
            torch.rand(3, 8, 8),
            torch.zeros(1, 2, 8, 8),
            "border",
            ValueError,
            r"image must have shape \[\*, \*, \*, \*\], got shape \[3, 8, 8\]",
        ),
        (
            torch.rand(1, 3, 8, 8),
            torch.zeros(1, 3, 8, 8),
            "border",
            ValueError,
            r"flow must have shape \[1, 2, 8, 8\], got shape \[1, 3, 8, 8\]",
        ),
        (torch.rand(2, 3, 8, 8), torch.zeros(1, 2, 8, 8), "border", ValueError, r"flow must have shape \[2, 2, 8, 8\]"),
        (torch.rand(1, 3, 8, 8), torch.zeros(1, 2, 8, 7), "border", ValueError, r"flow must have shape"),
        (
            torch.rand(1, 3, 8, 8),
            torch.zeros(1, 2, 8, 8, dtype=torch.float64),
            "border",
            TypeError,
            r"flow has dtype torch.float64 but image has torch.float32",
        ),
        (
            torch.rand(1, 3, 8, 8).half(),
            torch.zeros(1, 2, 8, 8).half(),
            "border",
            TypeError,
            r"image must be float32 or float64",
        ),
        (np.zeros((1, 3, 8, 8)), torch.zeros(1, 2, 8, 8), "border", TypeError, r"image must be a torch.Tensor"),
        (
            torch.rand(1, 3, 8, 8),
            torch.zeros(1, 2, 8, 8),
            "reflection",
            ValueError,
            r"padding must be one of \['border', 'zeros'\], got 'reflection'",
        ),
    ],
)
def test_bad_input(image, flow, padding, error, match):
    with pytest.raises(error, match=match):
        perceptcore.warp(image, flow, padding)


def test_ops_called_directly_reject_bad_arguments():
    image, flow = torch.rand(1, 3, 8, 8), torch.zeros(1, 2, 8, 8)
    with pytest.raises(ValueError, match="padding must be one of"):
        torch.ops.perceptcore.warp_bilinear(image, flow, "reflection")
    with pytest.raises(ValueError, match="flow: wrong shape"):
        torch.ops.perceptcore.warp_bilinear(image, torch.zeros(1, 2, 8, 7), "border")
    with pytest.raises(TypeError, match="flow: wrong dtype"):
        torch.ops.perceptcore.warp_bilinear(image, flow.double(), "border")


def cpu_runs(kernel: str) -> bool:
    cpuinfo = Path("/proc/cpuinfo")
    flags = set(cpuinfo.read_text().split()) if cpuinfo.exists() else set()
    return {"portable": True, "avx2": {"avx2", "fma"} <= flags, "avx512": {"avx512f", "fma"} <= flags}[kernel]


@pytest.mark.parametrize("kernel", ["portable", "avx2", "avx512"])
def test_each_float32_kernel_set_matches_float64(kernel):
    # The float32 forward, backward and flow jvp have intrinsics kernels for AVX-512 and AVX2 beside
    # the portable ones; PERCEPTCORE_WARP_KERNEL caps the choice, so that each set a CPU can run is
    # checked, in a process of its own, against the float64 (portable) kernels.
    if not cpu_runs(kernel):
        pytest.skip(f"this CPU cannot run the {kernel} kernels")
    code = """
import torch, perceptcore
from perceptcore import _core
torch.manual_seed(0)
worst = 0.0
for padding in ("border", "zeros"):
    # Rows of whole vectors (16) and with short tails (2 to 6 pixels), one group of channels and two.
    for shape in ((2, 3, 9, 11), (1, 2, 33, 70), (1, 2, 4, 5), (1, 6, 13, 21), (2, 5, 8, 16), (1, 3, 2, 2)):
        image = torch.rand(*shape, dtype=torch.float64)
        flow = torch.randn(shape[0], 2, *shape[2:], dtype=torch.float64) * 3
        flow[0, 0, 0, 0] = float("nan")
        flow[-1, 1, -1, -1] = float("inf")
        if shape[-1] == 5:  # samples a hair left of column 0 and above row 0
            flow = torch.zeros_like(flow)
            flow[:, 0, :, 0] = flow[:, 1, 0, :] = -1e-8
        grad = torch.randn_like(image)
        tangents = torch.randn(3, *flow.shape, dtype=torch.float64)
        results = []
        for dtype in (torch.float32, torch.float64):
            i, f = image.to(dtype).requires_grad_(), flow.to(dtype).requires_grad_()
            out = perceptcore.warp(i, f, padding)
            jvp = torch.func.vmap(
                lambda t: torch.func.jvp(lambda g: perceptcore.warp(image.to(dtype), g, padding), (flow.to(dtype),), (t,))[1]
            )(tangents.to(dtype))
            results.append([out, *torch.autograd.grad(out, (i, f), grad.to(dtype)), jvp])
        for a, b in zip(*results):
            assert torch.equal(a.isnan(), b.isnan())
            worst = max(worst, (a.double() - b).nan_to_num().abs().max().item())
print(_core.warp_kernel(), worst)
"""
    env = {**os.environ, "PERCEPTCORE_WARP_KERNEL": kernel}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    used, worst = out.stdout.split()
    assert used == kernel
    assert float(worst) < 1e-4


def test_unknown_kernel_name_is_a_value_error():
    code = "import torch, perceptcore; perceptcore.warp(torch.rand(1, 1, 4, 4), torch.zeros(1, 2, 4, 4))"
    env = {**os.environ, "PERCEPTCORE_WARP_KERNEL": "sse9"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode != 0
    assert "ValueError: PERCEPTCORE_WARP_KERNEL must be avx512, avx2 or portable, got 'sse9'" in out.stderr
