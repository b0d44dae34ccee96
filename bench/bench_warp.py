"""Bilinear flow warp: perceptcore.warp against F.grid_sample(align_corners=True) on the same grid.

The grid for grid_sample is built once, outside the timed region, so the anchor is grid_sample
alone. Cases: forward; forward + backward (gradients for image and flow); each against grid_sample and
against its memory floor, the time to stream the bytes it must move once through memory (the
forward reads the image and the flow and writes the output; the backward then reads grad_out,
the image and the flow and writes both gradients) at the bandwidth of a copy of a buffer well
past the caches, timed in alternation with ours; and, since grid_sample has no forward-mode AD
at all, a jacfwd-style vmap over 16 flow tangents against the same transform through
perceptcore's pure-torch warp (the CUDA path). The goals are printed with each ratio.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

import perceptcore
from _harness import parser, report, row, setup
from perceptcore import _pure_torch

COPY_BYTES = 256 << 20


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

    # The bandwidth: a copy of COPY_BYTES (read once, written once), far past any cache.
    source, target = torch.empty(COPY_BYTES // 4), torch.empty(COPY_BYTES // 4)
    source.fill_(1.0)
    target.fill_(0.0)

    def stream():
        target.copy_(source)

    image_flow_bytes = (image.numel() + flow.numel()) * 4
    forward_bytes = image_flow_bytes + image.numel() * 4
    backward_bytes = forward_bytes + grad_out.numel() * 4 + image_flow_bytes + image_flow_bytes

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
        floor_row(f"forward B={B} C={C} {S}x{S}", forward_ours, forward_bytes, stream, r),
        row(f"forward+backward B={B} C={C} {S}x{S}", backward_ours, "grid_sample", backward_anchor, r),
        floor_row(f"forward+backward B={B} C={C} {S}x{S}", backward_ours, backward_bytes, stream, r),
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
    print_goals(rows)


def floor_row(name: str, ours, moved_bytes: int, stream, repeats: int) -> dict:
    """ours against the time to move moved_bytes at the bandwidth stream() measures, timed in
    alternation with ours."""
    result = row(name, ours, "", stream, repeats)
    bandwidth = 2 * COPY_BYTES / result["anchor_seconds"]
    result["anchor"] = f"memory floor ({moved_bytes / 1e6:.1f} MB at {bandwidth / 1e9:.1f} GB/s, a copy's)"
    result["anchor_seconds"] = moved_bytes / bandwidth
    return result


def print_goals(rows: list[dict]) -> None:
    # Rows 0-3: forward and forward+backward, each against grid_sample then the floor.
    print("\n| goal | measured | wanted | met |\n|---|---:|---:|---|")
    for label, r, wanted in (
        ("forward: grid_sample / ours", rows[0], 2.0),
        ("forward+backward: grid_sample / ours", rows[2], 3.0),
    ):
        measured = r["anchor_seconds"] / r["seconds"]
        print(f"| {label} | {measured:.2f}x | >= {wanted:.1f}x | {'yes' if measured >= wanted else 'no'} |")
    for label, r in (("forward: ours / memory floor", rows[1]), ("forward+backward: ours / memory floor", rows[3])):
        measured = r["seconds"] / r["anchor_seconds"]
        print(f"| {label} | {measured:.2f}x | <= 1.5x | {'yes' if measured <= 1.5 else 'no'} |")


if __name__ == "__main__":
    main()
