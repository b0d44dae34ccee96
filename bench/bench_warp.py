"""Bilinear flow warp: perceptcore.warp against F.grid_sample(align_corners=True) on the same grid.

The grid for grid_sample is built once, outside the timed region, so the anchor is grid_sample
alone. Cases: forward; forward against the memory floor (one broadcast add that reads the image
and a flow channel's worth per pixel and writes an output: the traffic both kernels cannot
avoid); forward + backward (gradients for image and flow), against grid_sample and against its
memory floor (the forward's, then reading grad_out, image and flow and writing both gradients);
and, since grid_sample has no forward-mode AD at all, a jacfwd-style vmap over 16 flow tangents
against the same transform through perceptcore's pure-torch warp (the CUDA path).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

import perceptcore
from _harness import parser, report, row, setup
from perceptcore import _pure_torch


def flow_to_grid(flow: torch.Tensor) -> torch.Tensor:
    _, _, H, W = flow.shape
    ys, xs = torch.meshgrid(torch.arange(H, dtype=flow.dtype), torch.arange(W, dtype=flow.dtype), indexing="ij")
    return torch.stack([(xs + flow[:, 0]) * (2 / (W - 1)) - 1, (ys + flow[:, 1]) * (2 / (H - 1)) - 1], -1)


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--channels", type=int, default=3)
    p.add_argument("--size", type=int, default=256)
    args = p.parse_args()
    threads = setup(args)
    torch.manual_seed(0)
    B, C, S = args.batch, args.channels, args.size
    image = torch.rand(B, C, S, S)
    flow = torch.randn(B, 2, S, S) * 3
    grid = flow_to_grid(flow)
    max_diff = (
        (perceptcore.warp(image, flow) - F.grid_sample(image, grid, align_corners=True, padding_mode="border"))
        .abs()
        .max()
        .item()
    )

    def forward_ours():
        with torch.no_grad():
            perceptcore.warp(image, flow)

    def forward_anchor():
        with torch.no_grad():
            F.grid_sample(image, grid, align_corners=True, padding_mode="border")

    image_g = image.clone().requires_grad_()
    flow_g = flow.clone().requires_grad_()
    grid_g = grid.clone().requires_grad_()
    grad_out = torch.randn(B, C, S, S)

    def backward_ours():
        torch.autograd.grad(perceptcore.warp(image_g, flow_g), (image_g, flow_g), grad_out)

    def backward_anchor():
        out = F.grid_sample(image_g, grid_g, align_corners=True, padding_mode="border")
        torch.autograd.grad(out, (image_g, grid_g), grad_out)

    # Nearly the bytes a warp must move: read the image and one flow channel's worth, write an
    # output (a warp also reads the second flow channel). Out of cache, this is the floor.
    sink = torch.empty_like(image)

    def memory_floor():
        torch.add(image, flow[:, :1], out=sink)

    # The backward must also read grad_out, the image and the flow and write both gradients.
    grad_image_sink, grad_flow_sink = torch.empty_like(image), torch.empty_like(flow)

    def backward_memory_floor():
        memory_floor()
        torch.add(grad_out, image, out=grad_image_sink)
        torch.mul(flow, 2, out=grad_flow_sink)

    tangents = torch.randn(16, 1, 2, S, S)
    one_image, one_flow = image[:1], flow[:1]

    def jacfwd_like(warp_fn):
        def run():
            torch.func.vmap(lambda t: torch.func.jvp(lambda f: warp_fn(one_image, f, "border"), (one_flow,), (t,))[1])(
                tangents
            )

        return run

    r = args.repeats
    rows = [
        row(f"forward B={B} C={C} {S}x{S}", forward_ours, "grid_sample", forward_anchor, r),
        row(
            f"forward B={B} C={C} {S}x{S}", forward_ours, "memory floor (read image + flow, write out)", memory_floor, r
        ),
        row(f"forward+backward B={B} C={C} {S}x{S}", backward_ours, "grid_sample", backward_anchor, r),
        row(
            f"forward+backward B={B} C={C} {S}x{S}",
            backward_ours,
            "memory floor (forward's, read grad_out + image + flow, write gradients)",
            backward_memory_floor,
            r,
        ),
        row(
            f"vmap(jvp) 16 flow tangents, B=1 C={C} {S}x{S}",
            jacfwd_like(perceptcore.warp),
            "pure-torch warp",
            jacfwd_like(_pure_torch.warp_bilinear),
            r,
        ),
    ]
    report(f"warp (border padding, float32, {threads} threads)", rows, args, {"max_abs_diff_vs_grid_sample": max_diff})
    print(f"\nmax |ours - grid_sample| = {max_diff:.2e} (grid_sample rounds through normalised coordinates)")


if __name__ == "__main__":
    main()
