"""What warping can reach: the nearest reference warped by the simulator's exact flow (a benchmark).

For test states of a simulated store, the simulator renders the state and its nearest reference
state (the store's reference split) at each --sizes; the exact flow carries every robot pixel of
the test image to where that surface point is in the reference image (depth, the link's motion
by forward kinematics, projection: perceptcore.data.visibility). Warping the reference by that
flow on the robot's pixels, with the true background elsewhere, is what a 1-NN-FLOW with a
perfect flow and a perfect background would give: the floor of warping by the true motion. What
is left is resampling (a pixel on a link's edge is part link, part background), shading that
changes with the pose, and parts hidden in the reference. Rows: plain 1-NN and that floor, per
size, with mean L1 and RMS as in ``perceptcore eval forward``; trained forward runs (--runs) at
the store's own size on the same test frames, for comparison. For a k-NN-FLOW run it also
measures how far its flow from each test state to that same nearest reference is from the exact
flow, on the robot's pixels, next to the exact flow's own length (the error of no flow at all).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import perceptcore
from perceptcore.commands.eval_forward import image_metrics as metrics
from perceptcore.data import open as open_dataset
from perceptcore.data.scenes import Renderer, renderer_for
from perceptcore.data.visibility import carry
from perceptcore.models.checkpoint import load_model, read_config
from perceptcore.models.forward import KNNFlow


def rendered(renderer: Renderer, state: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(renderer.render(state)[0]).permute(2, 0, 1).float() / 255


def floor_at(store, size: int, states: np.ndarray, references: np.ndarray) -> tuple[dict, dict, tuple]:
    """(1-NN, exact-flow floor) metrics at ``size`` px over the given state pairs, and (exact
    flows [P, 2, S, S], robot masks [P, S, S]) of the pairs."""
    renderer = renderer_for(store.attrs, size)
    if renderer is None:
        raise SystemExit(f"error: {str(store.path)!r} was not rendered by the simulator; the floor needs it")
    truth, nearest, warped, flows, robots = [], [], [], [], []
    try:
        for x, xr in tqdm(list(zip(states, references)), desc=f"{size} px", unit="frame"):
            target, reference = rendered(renderer, x), rendered(renderer, xr)
            robot, _, flow = (torch.from_numpy(a) for a in carry(renderer, x, xr))
            moved = perceptcore.warp(reference[None], flow[None])[0]
            truth.append(target)
            nearest.append(reference)
            warped.append(torch.where(robot, moved, target))
            flows.append(flow)
            robots.append(robot)
    finally:
        renderer.close()
    truth_t = torch.stack(truth)
    return (
        metrics(torch.stack(nearest), truth_t),
        metrics(torch.stack(warped), truth_t),
        (torch.stack(flows), torch.stack(robots)),
    )


def flow_errors(
    model: KNNFlow, states: torch.Tensor, references: torch.Tensor, exact: torch.Tensor, robot: torch.Tensor
) -> dict:
    """Mean end-point error (px) of the model's flow from states [P, n] to references [P, n]
    against the exact flows [P, 2, S, S] on the robot pixels [P, S, S], and the exact flow's
    mean length there."""
    with torch.no_grad():
        flow = torch.cat(
            [model.flow_and_confidence(x, r[:, None])[0][:, 0] for x, r in zip(states.split(64), references.split(64))]
        )
    return {
        "flow_error_px": float((flow - exact).norm(dim=1)[robot].mean()),
        "exact_flow_px": float(exact.norm(dim=1)[robot].mean()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--data",
        type=Path,
        default=Path("results/forward_quality/arm4/data.h5"),
        help="a simulated store with reference and test splits (forward_quality.py renders this one)",
    )
    p.add_argument("--frames", type=int, default=200, help="test frames, evenly spaced over the test split")
    p.add_argument("--sizes", default="64,128,256", help="image sizes to render at")
    p.add_argument(
        "--runs", type=Path, nargs="*", default=[], help="trained forward runs to compare, at the store's size"
    )
    p.add_argument("--json", type=Path, default=None, help="write the results here as JSON")
    args = p.parse_args()
    if not args.data.is_file():
        raise SystemExit(f"error: --data {str(args.data)!r} does not exist (bench/forward_quality.py renders it)")
    test = open_dataset(args.data, split="test")
    reference = open_dataset(args.data, split="reference")
    index = perceptcore.NeighborIndex(reference.states.float(), reference.trajectory)
    rows = np.unique(np.linspace(0, len(test) - 1, min(args.frames, len(test))).round().astype(np.int64))
    states = test.states[rows].float()
    nearest, _ = index.query(states, 1)
    nearest_states = reference.states[nearest[:, 0]].float()
    pairs = (states.double().numpy(), nearest_states.double().numpy())

    results = []
    own_size = test.image_size[0]
    exact = None
    for size in (int(s) for s in args.sizes.split(",")):
        one_nn, floor, flows = floor_at(test, size, *pairs)
        exact = flows if size == own_size else exact
        results += [
            {"model": "1-NN", "size": size, **one_nn},
            {"model": "exact flow, true background", "size": size, **floor},
        ]
    truth = test.images(rows).permute(0, 3, 1, 2).float() / 255
    for run in args.runs:
        model = load_model(run, data=args.data).model
        with torch.no_grad():
            out = torch.cat([model.render(chunk) for chunk in states.split(64)])
        row = {"model": read_config(run).name, "size": own_size, **metrics(out, truth)}
        if isinstance(model, KNNFlow) and exact is not None:
            row.update(flow_errors(model, states, nearest_states, *exact))
        results.append(row)

    print(
        f"\n{len(rows)} test frames of {args.data}, pixels in [0, 1]; flows to the nearest reference, "
        f"end-point error on the robot's pixels\n"
    )
    print("| model | size | mean L1 | RMS | flow error (px) | exact flow (px) |\n|---|---:|---:|---:|---:|---:|")
    for r in results:
        flow = f"{r['flow_error_px']:.2f} | {r['exact_flow_px']:.2f}" if "flow_error_px" in r else " | "
        print(f"| {r['model']} | {r['size']} | {r['mean_l1']:.5f} | {r['rms']:.4f} | {flow} |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"data": str(args.data), "frames": len(rows), "rows": results}, indent=2))


if __name__ == "__main__":
    main()
