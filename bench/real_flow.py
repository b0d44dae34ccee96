"""k-NN-FLOW's learnt flow against the motion in real frames, and each joint's pixel motion (a benchmark).

For a store no simulator rendered, the motion between a test frame and its nearest reference is
measured from the two images: OpenCV's DIS optical flow, computed at ``--upscale`` times the
store's size (DIS's patches are 8 px) and scaled back, from the test frame to the reference, so
that warping the reference by it shows the test frame. Rows, on evenly spaced test frames, mean
L1 and RMS as in ``perceptcore eval forward``:

- 1-NN, the nearest reference as it is;
- the nearest reference warped by the optical flow, a floor for a 1-NN-FLOW whose flow is the
  frames' motion (it has seen the test frame, so it also follows whatever moved that the state
  does not describe);
- for each k-NN-FLOW run (``--runs``): the nearest reference warped by the run's flow to it, and
  the run's own image; the flow's end-point error against the optical flow where the optical
  flow moves at least ``--moving`` px, beside that of no flow at all.

Then each joint's pixel motion per degree, two ways, each the 99th percentile over the frame's
pixels: measured, the optical flow from ``--pairs`` reference frames to their nearest reference
of another trajectory, regressed per pixel on the pairs' joint differences (least squares over
all joints together; a joint that stays near one pose keeps its arm near the same pixels, where
one linear map holds); and the model's, the derivative of the first run's flow from each test
state to its nearest reference along that joint (forward mode, exact), the median over the
frames. A joint the recording hardly moves gives the model little to learn its derivative from.

``--error-map PNG`` writes, for the first run, a test frame beside the per-pixel mean absolute
error of the run's own images over the test frames (a colour map from 0 to its maximum), to
show where the error is.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

import perceptcore
from perceptcore.commands.eval_forward import image_metrics as metrics
from perceptcore.data import open as open_dataset
from perceptcore.data.optical_flow import optical_flow
from perceptcore.models.checkpoint import load_model
from perceptcore.models.forward import KNNFlow


def measured_motion_per_degree(split, pairs: int, upscale: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """([n], [n]): the 99th percentile over pixels of the optical flow's per-pixel regression on
    the joint differences of ``pairs`` frames of ``split`` and each one's nearest frame of another
    trajectory (px per degree); and the same with the joint differences shuffled over the pairs,
    what the regression gives where the flow has nothing to do with the joint (its noise floor)."""
    rows = torch.from_numpy(np.sort(np.random.default_rng(seed).choice(len(split), min(pairs, len(split)), False)))
    index = perceptcore.NeighborIndex(split.states.float(), split.trajectory)
    partners = index.query(split.states[rows].float(), 1, exclude=split.trajectory[rows])[0][:, 0]
    first, second = split.images(rows).numpy(), split.images(partners).numpy()
    flows = np.stack([optical_flow(a, b, upscale) for a, b in tqdm(list(zip(first, second)), "DIS flow, pairs")])
    steps = np.degrees((split.states[partners] - split.states[rows]).double().numpy())
    shuffled = steps[np.random.default_rng(seed + 1).permutation(len(steps))]
    return tuple(_regressed_speed(d, flows) for d in (steps, shuffled))


def _regressed_speed(steps: np.ndarray, flows: np.ndarray) -> np.ndarray:
    steps = np.concatenate([steps, np.ones((len(steps), 1))], axis=1)  # an intercept: a drift of the whole frame
    per_joint = np.linalg.lstsq(steps, flows.reshape(len(flows), -1), rcond=None)[0][:-1]  # [n, 2 H W]
    speed = np.linalg.norm(per_joint.reshape(len(per_joint), 2, -1), axis=1)
    return np.quantile(speed, 0.99, axis=1)


def pixel_motion_per_degree(model: KNNFlow, states: torch.Tensor, references: torch.Tensor) -> np.ndarray:
    """[frames, n]: per test state, the 99th percentile over pixels of |d flow / d joint| (px per degree)."""
    out = []
    for x, r in tqdm(list(zip(states, references)), desc="flow derivatives", unit="frame"):
        jac = torch.func.jacfwd(lambda v, r=r: model.flow_and_confidence(v[None], r[None, None])[0][0, 0])(x)
        speed = jac.norm(dim=0).flatten(0, 1)  # [H W, n] px per radian
        out.append(torch.quantile(speed.detach(), 0.99, dim=0).numpy() * math.pi / 180)
    return np.stack(out)


def write_error_map(path: Path, frame: np.ndarray, error: torch.Tensor, zoom: int = 6) -> None:
    """``frame`` (uint8 RGB [H, W, 3]) beside the colour-mapped ``error`` [H, W], each ``zoom``
    times as large."""
    H, W = error.shape
    scaled = (error / error.max().clamp_min(1e-12) * 255).round().byte().numpy()
    heat = cv2.applyColorMap(
        cv2.resize(scaled, (W * zoom, H * zoom), interpolation=cv2.INTER_NEAREST), cv2.COLORMAP_JET
    )
    still = cv2.resize(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), (W * zoom, H * zoom), interpolation=cv2.INTER_NEAREST)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.concatenate([still, heat], axis=1)):
        raise SystemExit(f"error: could not write {str(path)!r}")
    print(f"wrote {path}: a test frame and the mean absolute error per pixel (0 to {float(error.max()):.3f})")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="a store with reference and test splits")
    p.add_argument("--runs", type=Path, nargs="+", required=True, help="k-NN-FLOW runs trained on it")
    p.add_argument("--frames", type=int, default=300, help="test frames, evenly spaced over the test split")
    p.add_argument("--upscale", type=int, default=4, help="the optical flow's resolution over the store's")
    p.add_argument("--moving", type=float, default=0.5, help="px of optical flow that count as motion")
    p.add_argument("--pairs", type=int, default=2000, help="reference frame pairs for the measured motion")
    p.add_argument("--error-map", type=Path, default=None, help="write the first run's error map here (PNG)")
    p.add_argument("--json", type=Path, default=None, help="write the results here as JSON")
    args = p.parse_args()
    if not args.data.is_file():
        raise SystemExit(f"error: --data {str(args.data)!r} does not exist")
    test = open_dataset(args.data, split="test")
    reference = open_dataset(args.data, split="reference")
    index = perceptcore.NeighborIndex(reference.states.float(), reference.trajectory)
    rows = np.unique(np.linspace(0, len(test) - 1, min(args.frames, len(test))).round().astype(np.int64))
    states = test.states[rows].float()
    nearest = index.query(states, 1)[0][:, 0]
    nearest_states = reference.states[nearest].float()
    target_u8, reference_u8 = test.images(rows).numpy(), reference.images(nearest).numpy()
    truth = torch.from_numpy(target_u8).permute(0, 3, 1, 2).float() / 255
    refs = torch.from_numpy(reference_u8).permute(0, 3, 1, 2).float() / 255
    motion = torch.from_numpy(
        np.stack([optical_flow(t, r, args.upscale) for t, r in tqdm(list(zip(target_u8, reference_u8)), "DIS flow")])
    ).float()
    moving = motion.norm(dim=1) >= args.moving
    results = [
        {"model": "1-NN", **metrics(refs, truth)},
        {"model": "1-NN warped by the optical flow", **metrics(perceptcore.warp(refs, motion), truth)},
    ]
    motion_per_degree, first_name = None, None
    for run in args.runs:
        loaded = load_model(run, data=args.data)
        model, name = loaded.model, loaded.config.name
        if not isinstance(model, KNNFlow):
            raise SystemExit(f"error: {str(run)!r} is not a k-NN-FLOW run")
        with torch.no_grad():
            flow = torch.cat(
                [
                    model.flow_and_confidence(x, r[:, None])[0][:, 0]
                    for x, r in zip(states.split(64), nearest_states.split(64))
                ]
            )
            own = torch.cat([model.render(chunk) for chunk in states.split(64)])
        results += [
            {
                "model": f"1-NN warped by {name}'s flow",
                **metrics(perceptcore.warp(refs, flow), truth),
                "flow_error_px": float((flow - motion).norm(dim=1)[moving].mean()),
                "optical_flow_px": float(motion.norm(dim=1)[moving].mean()),
            },
            {"model": name, **metrics(own, truth)},
        ]
        if motion_per_degree is None:
            first_name = name
            motion_per_degree = pixel_motion_per_degree(model, states, nearest_states)
            if args.error_map is not None:
                write_error_map(args.error_map, target_u8[len(target_u8) // 2], (own - truth).abs().mean((0, 1)))

    print(
        f"\n{len(rows)} test frames of {args.data}, pixels in [0, 1]; flows to the nearest reference, "
        f"end-point error where the optical flow moves >= {args.moving} px ({100 * float(moving.float().mean()):.1f}% "
        f"of the pixels)\n"
    )
    print("| model | mean L1 | RMS | flow error (px) | optical flow (px) |\n|---|---:|---:|---:|---:|")
    for r in results:
        flow = f"{r['flow_error_px']:.2f} | {r['optical_flow_px']:.2f}" if "flow_error_px" in r else " | "
        print(f"| {r['model']} | {r['mean_l1']:.5f} | {r['rms']:.4f} | {flow} |")
    spread = np.degrees(test.states.double().std(0).numpy())
    measured, floor = measured_motion_per_degree(reference, args.pairs, args.upscale)
    median = np.median(motion_per_degree, axis=0)
    print(
        f"\nPixel motion per degree: measured ({args.pairs} reference frames and their nearest of another trajectory), "
        f"and {first_name}'s flow (median over the test frames)\n"
    )
    print("| joint | test spread (deg) | measured px/deg | its noise floor | model px/deg |")
    print("|---|---:|---:|---:|---:|")
    for name, s, m, z, f in zip(test.joint_names, spread, measured, floor, median):
        print(f"| {name} | {s:.1f} | {m:.3f} | {z:.3f} | {f:.3f} |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {
                    "data": str(args.data),
                    "frames": len(rows),
                    "rows": results,
                    "px_per_degree": dict(zip(test.joint_names, measured.tolist())),
                    "px_per_degree_noise_floor": dict(zip(test.joint_names, floor.tolist())),
                    "model_px_per_degree": dict(zip(test.joint_names, median.tolist())),
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
