"""What the flow-symmetry occlusion test can reach: the detector on the simulator's true flows (a benchmark).

For pairs of a simulated store with an occluder (``perceptcore data generate --occluder``), drawn
as ``perceptcore occlusion`` draws them (a frame and one of its --neighbours nearest reference
states), the simulator gives at each --sizes the true flow both ways and which robot pixels of
o1 the move hides (perceptcore.data.visibility). The symmetry test |f12(p) + f21(p + f12(p))| >
threshold on those flows is what a perfect flow network would score. Its settings (threshold,
slack 0 or 1 px, bilinear or nearest reading of the back flow) are tuned on val pairs and scored
on test pairs, per size, as in the experiment; thresholds scale with the size, so that they
stand for the same part of the image. Rows: per size and back-flow reading, the robot pixels'
mean motion, the share of them hidden, and precision, recall and IoU on test.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from perceptcore.data import open as open_dataset
from perceptcore.data.scenes import renderer_for
from perceptcore.data.visibility import carry, true_flow
from perceptcore.experiments.occlusion import SETTINGS, SLACKS, THRESHOLDS, round_trip_table, scores, state_pairs
from perceptcore.occlusion import SAMPLINGS


def true_items(store, size: int, pairs: list[tuple[int, int]], desc: str) -> list[dict]:
    """Robot pixels, true occlusion and the true flows' symmetry errors of each pair at ``size``."""
    renderer = renderer_for(store.attrs, size)
    if renderer is None:
        raise SystemExit(f"error: {str(store.path)!r} was not rendered by the simulator; the floor needs it")
    items = []
    try:
        for i1, i2 in tqdm(pairs, desc=desc, unit="pair"):
            x1, x2 = store.states[i1].double().numpy(), store.states[i2].double().numpy()
            robot, truth, f12 = carry(renderer, x1, x2)
            f21 = true_flow(renderer, x2, x1)
            motion = float(np.linalg.norm(f12, axis=0)[robot].mean()) if robot.any() else 0.0
            items.append(
                {
                    "robot": robot,
                    "truth": truth,
                    "motion": motion,
                    "error": round_trip_table(torch.from_numpy(f12), torch.from_numpy(f21), SETTINGS),
                }
            )
    finally:
        renderer.close()
    return items


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--data",
        type=Path,
        default=Path("results/forward_quality/arm4_occluder/data.h5"),
        help="a simulated store with an occluder and reference, val and test splits (tracking_quality.py "
        "renders this one)",
    )
    p.add_argument("--pairs", type=int, default=200, help="val pairs and test pairs, each (default 200)")
    p.add_argument(
        "--neighbours",
        type=int,
        default=10,
        help="x2 is one of x1's this many nearest reference states (default 10, as the experiment)",
    )
    p.add_argument("--sizes", default="64,128,256", help="image sizes to render at")
    p.add_argument("--json", type=Path, default=None, help="write the results here as JSON")
    args = p.parse_args()
    if not args.data.is_file():
        raise SystemExit(f"error: --data {str(args.data)!r} does not exist")
    if args.pairs < 1 or args.neighbours < 1:
        raise SystemExit("error: --pairs and --neighbours must be >= 1")
    store = open_dataset(args.data)
    rng = np.random.default_rng(0)
    test_pairs = state_pairs(store, "test", args.pairs, rng, args.neighbours)
    val_pairs = state_pairs(store, "val", args.pairs, rng, args.neighbours)
    rows = []
    for size in (int(s) for s in args.sizes.split(",")):
        scale = size / store.image_size[0]
        val, test = (
            true_items(store, size, pairs, f"{size} px {name}")
            for name, pairs in (("val", val_pairs), ("test", test_pairs))
        )
        motion = float(np.mean([it["motion"] for it in test]))
        hidden = sum(int(it["truth"].sum()) for it in test) / max(sum(int(it["robot"].sum()) for it in test), 1)
        for sampling in SAMPLINGS:
            grid = [scores(val, t * scale, s, sampling=sampling) for s in SLACKS for t in THRESHOLDS]
            best = max(grid, key=lambda r: r["iou"])
            rows.append(
                {
                    "size": size,
                    "motion_px": motion,
                    "hidden": hidden,
                    **scores(test, best["threshold_px"], best["slack_px"], sampling=sampling),
                }
            )

    print(
        f"\n{len(test_pairs)} test pairs of {args.data} (x2 among x1's {args.neighbours} nearest reference states); "
        "the symmetry test on the true flows, settings tuned on as many val pairs\n"
    )
    print("| size | robot motion (px) | hidden | back flow | threshold (px) | slack (px) | precision | recall | IoU |")
    print("|---:|---:|---:|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['size']} | {r['motion_px']:.2f} | {r['hidden']:.3f} | {r['sampling']} | {r['threshold_px']:g} | "
            f"{r['slack_px']} | {r['precision']:.3f} | {r['recall']:.3f} | {r['iou']:.3f} |"
        )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"data": str(args.data), "neighbours": args.neighbours, "rows": rows}, indent=2)
        )


if __name__ == "__main__":
    main()
