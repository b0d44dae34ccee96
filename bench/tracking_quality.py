"""Inverse model, trackers and occlusion detection against their targets (a benchmark, not a test).

arm4 at 64x64 with the small presets, each model trained for at most --minutes:
the inverse CNN on --inverse-frames uniform frames of its own, 2-NN-FLOW and DECONV on arm4
uniform (the data and forward runs of forward_quality.py, shared when both write to the same -o),
a 1-NN-FLOW on arm4 uniform with the occluder. Then the process noise gamma is chosen on three
smooth val trajectories (rendered with another seed), and with it the tracking experiment runs
on three 450-frame smooth test trajectories (EKFs from 10 and 20 degree prior offsets, on sharp
and 1 px blurred images, and the hybrids); last, the occlusion experiment on 200 test pairs.
Prints the inverse model's test RMSE, the tracking table, the occlusion scores and each target
with whether it is met:

- inverse RMSE <= 2 degrees on every joint (test split);
- an EKF from a 10 degree offset converges: second-half RMSE below 2 degrees on every joint;
- the hybrid's RMSE <= the inverse tracker's on every joint;
- occlusion IoU >= 0.5;
- EKF >= 30 updates/s and inverse tracker >= 100 frames/s.

Stages already done (a dataset, a finished run) are reused when the script is run again.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from statistics import mean

from forward_quality import add_data_arguments, forward_run, precision, rendered, uniform_data
from perceptcore.data import sim
from perceptcore.experiments.eval_tracking import results_markdown as track_markdown
from perceptcore.experiments.eval_tracking import track_experiment
from perceptcore.experiments.occlusion import occlusion_experiment, results_markdown
from perceptcore.models import TrainOptions
from perceptcore.training.inverse import (
    InverseSettings,
    evaluate_inverse,
    inverse_table_markdown,
    train_inverse,
)

SMOOTH = {"trajectories": 3, "frames": 450}
FORWARD_MODELS = {"knnflow2": ("knnflow", 2), "deconv": ("deconv", 1)}  # name: (model, k)
GAMMAS = (1e-8, 1e-7, 1e-6, 1e-5)  # process noise candidates, rad^2 per frame


def smooth_data(folder: Path, args: argparse.Namespace, name: str = "smooth", seed: int = 3) -> Path:
    """``folder/NAME.h5``: smooth trajectories for tracking, rendered unless there."""
    data = folder / f"{name}.h5"
    if not rendered(data, SMOOTH["trajectories"] * SMOOTH["frames"], args.supersample):
        sim.generate(
            data,
            scene="arm4",
            mode="smooth",
            image_size=64,
            seed=seed,
            workers=args.workers,
            splits="test=1.0",
            supersample=args.supersample,
            **SMOOTH,
        )
    return data


def inverse_data(folder: Path, args: argparse.Namespace) -> Path:
    """``folder/inverse_data.h5``: --inverse-frames uniform arm4 frames at 64x64 (and --val for
    validation) with a seed of their own, rendered unless there. In simulation frames are cheap
    (90k render in about 4 minutes on 2 cores, 20 to 25 with --supersample 4), and with the 30k
    frames of the forward models the inverse CNN's test RMSE was 1.5 to 1.9 times its training
    RMSE."""
    data = folder / "inverse_data.h5"
    total = args.inverse_frames + args.val
    if not rendered(data, total, args.supersample):
        sim.generate(
            data,
            scene="arm4",
            mode="uniform",
            n=total,
            image_size=64,
            seed=5,
            workers=args.workers,
            splits=f"train={args.inverse_frames},val={args.val}",
            supersample=args.supersample,
        )
    return data


def select_gamma(inverse_run: Path, forward: list[Path], val: Path, folder: Path) -> tuple[float, list[dict]]:
    """The gamma of GAMMAS whose EKFs (from 10 degrees) and hybrids track the val trajectories
    best: the least mean, over those trackers, of each one's worst joint's second-half RMSE."""
    scores = []
    for gamma in GAMMAS:
        results = track_experiment(inverse_run, forward, val, folder / f"gamma_{gamma:g}", offsets=(10.0,), gamma=gamma)
        filters = [s for s in results["summary"] if s["label"] != "INVERSE"]
        scores.append({"gamma": gamma, "worst_joint_deg": mean(max(s["second_half_rmse_deg"]) for s in filters)})
    return min(scores, key=lambda s: s["worst_joint_deg"])["gamma"], scores


def targets(inverse: dict, tracking: dict, occlusion: dict | None) -> list[tuple[str, str, bool]]:
    """(target, what was measured, met) for each target of the module docstring."""
    rows = [
        (
            "inverse RMSE <= 2 deg, every joint",
            ", ".join(f"{v:.2f}" for v in inverse["rmse_deg"]),
            max(inverse["rmse_deg"]) <= 2.0,
        )
    ]
    summary = {s["label"]: s for s in tracking["summary"]}
    reference = summary["INVERSE"]
    for label, s in summary.items():
        if label.startswith("EKF") and label.endswith("+10°"):
            half = s["second_half_rmse_deg"]
            rows.append(
                (f"{label}: 2nd-half RMSE < 2 deg, every joint", ", ".join(f"{v:.2f}" for v in half), max(half) < 2.0)
            )
            rows.append((f"{label}: >= 30 updates/s", f"{s['fps']:.0f}", s["fps"] >= 30))
        if label.startswith("HYBRID"):
            worse = [a - b for a, b in zip(s["rmse_deg"], reference["rmse_deg"])]
            rows.append(
                (
                    f"{label}: RMSE <= inverse, every joint",
                    "difference " + ", ".join(f"{v:+.2f}" for v in worse),
                    max(worse) <= 0.0,
                )
            )
    rows.append(("inverse tracker >= 100 frames/s", f"{reference['fps']:.0f}", reference["fps"] >= 100))
    if occlusion is not None:
        test = occlusion["test"]
        rows.append(("occlusion IoU >= 0.5", f"{test['iou']:.3f}", test["iou"] >= 0.5))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_data_arguments(p)
    p.add_argument(
        "--inverse-frames",
        type=int,
        default=90000,
        help="uniform arm4 frames rendered for the inverse CNN alone (default 90000; 0: it learns from "
        "the forward models' 20k train and 10k reference frames)",
    )
    p.add_argument(
        "--forward",
        nargs="+",
        choices=FORWARD_MODELS,
        default=list(FORWARD_MODELS),
        help="the forward models whose EKFs and hybrids run (default both)",
    )
    p.add_argument("--no-occlusion", action="store_true", help="skip the occluder data, its model and the experiment")
    p.add_argument("-o", "--output", type=Path, default=Path("results/forward_quality"))
    args = p.parse_args()
    arm4 = args.output / "arm4"
    data = uniform_data(arm4, "arm4", args)
    smooth = smooth_data(arm4, args)
    smooth_val = smooth_data(arm4, args, "smooth_val", seed=4)
    inverse_run = arm4 / "inverse"
    if not (inverse_run / "config.json").is_file():
        own = args.inverse_frames > 0
        frames, splits = (inverse_data(arm4, args), "train") if own else (data, "train,reference")
        train_inverse(
            inverse_run,
            InverseSettings(train_splits=splits),
            data=frames,
            options=TrainOptions(minutes=args.minutes, precision=precision(args)),
        )
    forward = [forward_run(arm4, data, *FORWARD_MODELS[name], args) for name in args.forward]
    inverse = evaluate_inverse(inverse_run, data, arm4 / "inverse_eval")
    gamma, gamma_scores = select_gamma(inverse_run, forward, smooth_val, arm4 / "track_val")
    tracking = track_experiment(inverse_run, forward, smooth, arm4 / "track", blurs=(0.0, 1.0), gamma=gamma)
    occlusion = None
    if not args.no_occlusion:
        occluder_folder = args.output / "arm4_occluder"
        occluder = uniform_data(occluder_folder, "arm4", args, occluder=True)
        occlusion_run = forward_run(occluder_folder, occluder, "knnflow", 1, args)
        occlusion = occlusion_experiment(occlusion_run, occluder, occluder_folder / "occlusion")
    print("\n" + inverse_table_markdown(inverse))
    print(
        "Process noise on the smooth val trajectories (mean over the EKFs from 10 deg and the hybrids of the worst "
        "joint's 2nd-half RMSE, deg):\n\n| gamma | worst joint |\n|---:|---:|"
    )
    for score in gamma_scores:
        print(
            f"| {score['gamma']:g}{' (chosen)' if score['gamma'] == gamma else ''} | {score['worst_joint_deg']:.2f} |"
        )
    print("\n" + track_markdown(tracking) + ("\n" + results_markdown(occlusion) if occlusion else ""))
    rows = targets(inverse, tracking, occlusion)
    print("| target | measured | met |\n|---|---|---|")
    for target, measured, met in rows:
        print(f"| {target} | {measured} | {'yes' if met else 'NO'} |")
    summary = {
        "inverse": inverse,
        "gamma": gamma,
        "gamma_scores": gamma_scores,
        "tracking": tracking["summary"],
        "occlusion": occlusion["test"] if occlusion else None,
        "targets": [{"target": t, "measured": m, "met": ok} for t, m, ok in rows],
    }
    (args.output / "tracking_quality.json").write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
