"""Forward-model quality, the paper's Table I protocol on 2 CPU cores (a benchmark, not a test).

Renders arm4 (and with --scene dual6, dual6) uniform at 64x64: 20k train, 10k reference, 1k test
frames (plus a small validation split), trains 1-, 2-, 5-NN-FLOW, DECONV and the GAN for at most
--minutes each with the small preset, evaluates all with 1-NN on the test split and prints the
table, the training minutes and samples/s of each model, and the paper's margin checks:
1-NN-FLOW mean L1 <= 0.25x DECONV and <= 0.22x 1-NN, RMS <= 0.66x DECONV and <= 0.29x 1-NN.
Stages already done (the dataset, a finished run) are reused when the script is run again.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from perceptcore.commands.eval_forward import evaluate_forward, table_markdown
from perceptcore.data import info, sim
from perceptcore.models import TrainOptions, read_config
from perceptcore.models.config import PRECISIONS
from perceptcore.training.forward import ForwardSettings, train_forward
from perceptcore.training.loop import native_bf16

MODELS = [("knnflow", 1), ("knnflow", 2), ("knnflow", 5), ("deconv", 1), ("gan", 1), ("nn", 1)]
PAPER_MARGINS = {("DECONV", "mean_l1"): 0.25, ("1-NN", "mean_l1"): 0.22, ("DECONV", "rms"): 0.66, ("1-NN", "rms"): 0.29}


def add_data_arguments(p: argparse.ArgumentParser) -> None:
    """The protocol's split sizes and budget (also used by tracking_quality.py)."""
    p.add_argument("--minutes", type=float, default=30.0, help="training budget per model (default 30)")
    p.add_argument("--train", type=int, default=20000)
    p.add_argument("--reference", type=int, default=10000)
    p.add_argument("--test", type=int, default=1000)
    p.add_argument("--val", type=int, default=500)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument(
        "--supersample",
        type=int,
        default=1,
        help="colour samples per pixel side when rendering (default 1; 4 is what a camera's pixel area gives)",
    )
    p.add_argument(
        "--precision",
        choices=(*PRECISIONS, "auto"),
        default="auto",
        help="training precision (default auto: bf16 where the CPU has bfloat16 instructions, where it "
        "doubled the inverse CNN's samples/s, else fp32)",
    )


def precision(args: argparse.Namespace) -> str:
    """--precision, with auto resolved for the CPU it runs on."""
    if args.precision != "auto":
        return args.precision
    return "bf16" if native_bf16() else "fp32"


def rendered(data: Path, frames: int, supersample: int) -> bool:
    """Whether ``data`` holds ``frames`` frames rendered with ``supersample``."""
    found = info(data) if data.is_file() else None
    return found is not None and found["frames"] == frames and found["source"].get("supersample", 1) == supersample


def uniform_data(folder: Path, scene: str, args: argparse.Namespace, occluder: bool = False) -> Path:
    """``folder/data.h5``: the scene's uniform states at 64x64 in the protocol's splits, rendered
    unless a file with that many frames and that --supersample is there."""
    folder.mkdir(parents=True, exist_ok=True)
    data = folder / "data.h5"
    total = args.train + args.reference + args.test + args.val
    if not rendered(data, total, args.supersample):
        splits = f"reference={args.reference},train={args.train},val={args.val},test={args.test}"
        sim.generate(
            data,
            scene=scene,
            mode="uniform",
            n=total,
            image_size=64,
            seed=4 if occluder else 0,
            occluder=occluder,
            workers=args.workers,
            splits=splits,
            supersample=args.supersample,
        )
    return data


def forward_run(folder: Path, data: Path, model: str, k: int, args: argparse.Namespace) -> Path:
    """``folder/<model><k>``, trained for --minutes at --precision with the small preset unless
    already done."""
    run = folder / f"{model}{k}"
    if not (run / "config.json").is_file():
        options = TrainOptions(minutes=args.minutes, precision=precision(args))
        train_forward(run, ForwardSettings(model, k, paint=False), data=data, options=options)
    return run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="arm4", choices=["arm4", "dual6"])
    add_data_arguments(p)
    p.add_argument("--models", default=",".join(f"{m}{k}" for m, k in MODELS), help="e.g. knnflow1,deconv1,nn1")
    p.add_argument("-o", "--output", type=Path, default=Path("results/forward_quality"))
    args = p.parse_args()
    out = args.output / args.scene
    data = uniform_data(out, args.scene, args)
    runs = [forward_run(out, data, model, k, args) for model, k in MODELS if f"{model}{k}" in args.models.split(",")]
    table = evaluate_forward(runs, data, out / "eval")
    print("\n" + table_markdown(table))
    print("| Model | training minutes | epochs | samples/s |\n|---|---:|---:|---:|")
    for run in runs:
        c = read_config(run)
        rate = c.history[-1].get("samples_per_s", 0.0) if c.history else 0.0
        print(f"| {c.name} | {c.seconds / 60:.1f} | {c.epoch} | {rate:.0f} |")
    rows = {r["model"]: r for r in table["rows"]}
    checks = []
    for flow in ("1-NN-FLOW", "2-NN-FLOW"):
        for other in ("DECONV", "GAN", "1-NN"):
            for metric in ("mean_l1", "rms"):
                if flow in rows and other in rows:
                    checks.append(
                        {
                            "model": flow,
                            "vs": other,
                            "metric": metric,
                            "ratio": rows[flow][metric] / rows[other][metric],
                        }
                    )
    print("\n| check | ratio | paper's margin | met |\n|---|---:|---:|---|")
    for c in checks:
        margin = PAPER_MARGINS.get((c["vs"], c["metric"])) if c["model"] == "1-NN-FLOW" else None
        margin = margin if margin is not None else 1.0
        c.update(margin=margin, met=c["ratio"] < margin)
        print(
            f"| {c['model']} {c['metric']} / {c['vs']} | {c['ratio']:.3f} | < {margin:g} | {'yes' if c['met'] else 'NO'} |"
        )
    (out / "quality.json").write_text(json.dumps({"table": table, "checks": checks}, indent=2))


if __name__ == "__main__":
    main()
