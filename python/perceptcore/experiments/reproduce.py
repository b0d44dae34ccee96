"""``perceptcore reproduce``: every experiment of the paper, and ours past it, into one report.

Stages (``--stages`` picks groups or single stages by name):

- ``data/<set>``: arm4 and dual6 uniform (Table I), arm4 linear trajectories (Table II, the
  real-robot protocol scaled from its 500 trajectories), arm4 smooth test trajectories
  (tracking) and arm4 uniform with the occluder (occlusion);
- ``train/<set>/<model>``: 1-, 2-, 5-NN-FLOW, DECONV, GAN and 1-NN on each of the first three,
  the inverse CNN on arm4 uniform, a 1-NN-FLOW on the occluder set;
- ``eval/table1``, ``eval/table2``, ``video`` (a Fig. 5b-style strip), ``track``, ``occlusion``;
- ``report``: ``report.md`` and a self-contained ``report.html``.

Each stage is cached in ``DIR/stages/<name>/`` under a key of its configuration and of the keys
of the stages it reads: a rerun, or a run after an interruption, redoes only what changed or is
missing. A stage left out by ``--stages`` must already be done with the same configuration.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from importlib.metadata import version
from pathlib import Path

import numpy as np
import torch

from .._io import OwnedFolder, atomic_output, write_png
from ..commands.eval_forward import evaluate_forward
from ..commands.figures import grid_scale, labelled_grid, to_uint8
from ..data import open as open_dataset
from ..data import sim
from ..models.checkpoint import load_model
from ..models.config import TrainOptions
from ..settings import OnBatchDevice, SettingError, names, setting
from ..training.forward import ForwardSettings, train_forward
from ..training.inverse import InverseSettings, evaluate_inverse, train_inverse
from ..training.loop import cpu_name
from .eval_tracking import track_experiment
from .occlusion import occlusion_experiment
from .report import Report

FORWARD = (("knnflow", 5), ("knnflow", 2), ("knnflow", 1), ("deconv", 1), ("gan", 1), ("nn", 1))  # the paper's order
NAMES = {
    ("knnflow", 5): "5-NN-FLOW",
    ("knnflow", 2): "2-NN-FLOW",
    ("knnflow", 1): "1-NN-FLOW",
    ("deconv", 1): "DECONV",
    ("gan", 1): "GAN",
    ("nn", 1): "1-NN",
}
# The paper's Tables I (simulated WAM and PR2) and II (real WAM): (mean L1, RMS).
PAPER_TABLE1 = {
    "arm4": {
        "5-NN-FLOW": (0.00255, 0.02319),
        "2-NN-FLOW": (0.00222, 0.02171),
        "1-NN-FLOW": (0.00183, 0.01905),
        "DECONV": (0.00726, 0.02871),
        "GAN": (0.03552, 0.04262),
        "1-NN": (0.00838, 0.06471),
    },
    "dual6": {
        "5-NN-FLOW": (0.00878, 0.04546),
        "2-NN-FLOW": (0.00867, 0.04843),
        "1-NN-FLOW": (0.00616, 0.03868),
        "DECONV": (0.01567, 0.04566),
        "GAN": (0.12373, 0.08151),
        "1-NN": (0.02617, 0.12283),
    },
}
PAPER_TABLE2 = {
    "5-NN-FLOW": (0.01246, 0.02852),
    "2-NN-FLOW": (0.01084, 0.02269),
    "1-NN-FLOW": (0.01223, 0.02510),
    "DECONV": (0.01303, 0.02832),
    "GAN": (0.01417, 0.03017),
    "1-NN": (0.01786, 0.05210),
}


@dataclass(frozen=True)
class Preset:
    size: int
    uniform: dict  # split counts of the uniform sets
    linear_trajectories: int
    linear_frames: int
    smooth_trajectories: int
    smooth_frames: int
    forward_minutes: float | None  # budget per forward model (None: forward_epochs)
    inverse_minutes: float | None
    epochs: int | None  # instead of minutes (tiny)
    model_preset: str
    pairs: int
    offsets: tuple[float, ...] = (10.0, 20.0)


PRESETS = {
    # End-to-end in minutes, for tests: tiny data, one epoch each.
    "tiny": Preset(32, {"reference": 60, "train": 60, "val": 20, "test": 20}, 30, 6, 1, 16, None, None, 1, "small", 8),
    # 2 CPU cores, within two hours.
    "small": Preset(
        64, {"reference": 4000, "train": 6000, "val": 500, "test": 1000}, 100, 60, 3, 450, 4.5, 9.0, None, "small", 200
    ),
    # The paper's sizes: for a GPU.
    "paper": Preset(
        256,
        {"reference": 10000, "train": 20000, "val": 1000, "test": 1000},
        500,
        100,
        5,
        450,
        60.0,
        60.0,
        None,
        "paper",
        500,
    ),
}
GROUPS = ("data", "train", "eval", "video", "track", "occlusion", "report")
# The tracking stage runs each EKF on sharp images (the paper's) and blurred by 1 px (ours, wider basin),
# its estimates kept within the training joint range.
TRACK_BLURS = (0.0, 1.0)


class Pipeline:
    """Runs named stages, each cached under the key of its configuration."""

    def __init__(self, out: Path, selected: list[str] | None, progress: bool) -> None:
        self.out, self.selected, self.progress = out, selected, progress
        self.done: dict[str, dict] = {}

    def _wanted(self, name: str) -> bool:
        return self.selected is None or any(name == s or name.startswith(s.rstrip("/") + "/") for s in self.selected)

    def run(self, name: str, config: dict, fn: Callable[[Path], dict]) -> dict:
        """The stage's result: cached when its key matches, else computed by ``fn(folder)``."""
        key = hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]
        folder = self.out / "stages" / name
        record = folder / "stage.json"
        if record.is_file():
            stored = json.loads(record.read_text())
            if stored["key"] == key:
                self.done[name] = {**stored, "cached": True}
                if self.progress:
                    print(f"[reproduce] {name}: cached")
                return stored["result"]
        if not self._wanted(name):
            raise SettingError(f"stage {name} is not done with this configuration; run it (add it to `stages`)")
        if folder.exists():
            shutil.rmtree(folder)  # an interrupted or outdated stage starts over
        folder.mkdir(parents=True)
        if self.progress:
            print(f"[reproduce] {name}: running")
        started = time.monotonic()
        result = fn(folder)
        entry = {"key": key, "config": config, "result": result, "seconds": time.monotonic() - started}
        with atomic_output(record) as tmp:
            tmp.write_text(json.dumps(entry, indent=2, default=str))
        self.done[name] = {**entry, "cached": False}
        return result


@dataclass(frozen=True)
class ReproduceSettings(OnBatchDevice):
    """What ``perceptcore reproduce`` runs: the preset's sizes and budgets, which stages, where."""

    preset: str = setting(
        "small",
        "small: 2 CPU cores, under two hours; paper: 256 px, for a GPU; tiny: minutes",
        choices=tuple(PRESETS),
    )
    stages: list[str] | None = setting(
        None, "only these stages or groups (data, train, eval, video, track, occlusion, report)", parse=names
    )
    force: bool = setting(False, "write into a folder that holds other files (reproduce's own files only)")
    progress: bool = setting(True, "progress bars and a line per stage", cli=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.preset not in PRESETS:
            raise SettingError(f"unknown `preset` {self.preset!r}; choose one of {', '.join(PRESETS)}")
        for stage in self.stages or []:
            if stage.split("/")[0] not in GROUPS:
                raise SettingError(f"`stages`: unknown stage {stage!r}; groups are {', '.join(GROUPS)}")


@dataclass(frozen=True)
class Stage:
    """One step of the reproduction. Its cache key is made of ``config`` and the keys of the
    stages in ``reads`` (each under its own name in the key); ``run(ctx, folder)`` computes it."""

    name: str
    run: Callable[[Context, Path], dict]
    config: dict = dataclasses.field(default_factory=dict)
    reads: dict[str, str] = dataclasses.field(default_factory=dict)


@dataclass
class Context:
    """What the stages share: the settings, the preset and each finished stage's result."""

    settings: ReproduceSettings
    preset: Preset
    results: dict[str, dict] = dataclasses.field(default_factory=dict)

    def path(self, data: str) -> str:
        return self.results[f"data/{data}"]["path"]

    def run_of(self, data: str, model: str) -> str:
        return self.results[f"train/{data}/{model}"]["run"]

    def options(self, minutes: float | None, batch_size: int = 32) -> TrainOptions:
        s, p = self.settings, self.preset
        return TrainOptions(
            epochs=p.epochs, minutes=minutes, batch_size=batch_size, device=s.device, progress=s.progress
        )


def data_specs(p: Preset) -> dict[str, dict]:
    """The simulated sets: the ``data generate`` fields of each (image size and workers aside)."""
    splits = ",".join(f"{k}={v}" for k, v in p.uniform.items())
    n_uniform = sum(p.uniform.values())
    return {
        "arm4_uniform": dict(scene="arm4", mode="uniform", n=n_uniform, splits=splits, seed=0),
        "dual6_uniform": dict(scene="dual6", mode="uniform", n=n_uniform, splits=splits, seed=1),
        "arm4_linear": dict(
            scene="arm4",
            mode="linear",
            trajectories=p.linear_trajectories,
            frames=p.linear_frames,
            splits="reference=0.3,train=0.5,val=0.1,test=0.1",
            seed=2,
        ),
        "arm4_smooth": dict(
            scene="arm4",
            mode="smooth",
            trajectories=p.smooth_trajectories,
            frames=p.smooth_frames,
            splits="test=1.0",
            seed=3,
        ),
        "arm4_occluder": dict(scene="arm4", mode="uniform", n=n_uniform, occluder=True, splits=splits, seed=4),
    }


def _generate(name: str, spec: dict):
    def run(ctx: Context, folder: Path) -> dict:
        size, progress = ctx.preset.size, ctx.settings.progress
        return {"path": str(sim.generate(folder / f"{name}.h5", image_size=size, workers=2, progress=progress, **spec))}

    return run


def _train(data: str, model: str, k: int):
    def run(ctx: Context, folder: Path) -> dict:
        settings = ForwardSettings(model, k, ctx.preset.model_preset, paint=False)
        train_forward(folder / "run", settings, data=ctx.path(data), options=ctx.options(ctx.preset.forward_minutes))
        return {"run": str(folder / "run")}

    return run


def _train_inverse(ctx: Context, folder: Path) -> dict:
    options = ctx.options(ctx.preset.inverse_minutes, 64)
    train_inverse(
        folder / "run", InverseSettings(ctx.preset.model_preset), data=ctx.path("arm4_uniform"), options=options
    )
    return {"run": str(folder / "run")}


def _evaluate(sets: tuple[str, ...]):
    def run(ctx: Context, folder: Path) -> dict:
        device, progress = ctx.settings.device, ctx.settings.progress
        return {
            s: evaluate_forward(
                [ctx.run_of(s, f"{m}{k}") for m, k in FORWARD],
                ctx.path(s),
                folder / s,
                device=device,
                progress=progress,
            )["rows"]
            for s in sets
        }

    return run


def _video(ctx: Context, folder: Path) -> dict:
    runs = [ctx.run_of("arm4_linear", t) for t in VIDEO_MODELS]
    return video_strip(folder, ctx.path("arm4_linear"), runs, ctx.settings.device)


def _track(ctx: Context, folder: Path) -> dict:
    results = track_experiment(
        ctx.run_of("arm4_uniform", "inverse"),
        [ctx.run_of("arm4_uniform", "knnflow2"), ctx.run_of("arm4_uniform", "deconv1")],
        ctx.path("arm4_smooth"),
        folder,
        offsets=ctx.preset.offsets,
        blurs=TRACK_BLURS,
        progress=ctx.settings.progress,
    )
    return {"summary": results["summary"], "joint_names": results["joint_names"], "folder": str(folder)}


def _occlusion(ctx: Context, folder: Path) -> dict:
    run, data = ctx.run_of("arm4_occluder", "knnflow1"), ctx.path("arm4_occluder")
    results = occlusion_experiment(run, data, folder, pairs=ctx.preset.pairs, progress=ctx.settings.progress)
    return {**results, "folder": str(folder)}


def _inverse_eval(ctx: Context, folder: Path) -> dict:
    return evaluate_inverse(
        ctx.run_of("arm4_uniform", "inverse"), ctx.path("arm4_uniform"), folder, device=ctx.settings.device
    )


VIDEO_MODELS = ("knnflow1", "deconv1", "gan1")  # Fig. 5b's rows


def stages(p: Preset, device: str) -> list[Stage]:
    """The reproduction, in order: each stage after the stages it reads."""
    table: list[Stage] = [Stage(f"data/{name}", _generate(name, spec), spec) for name, spec in data_specs(p).items()]
    for data in ("arm4_uniform", "dual6_uniform", "arm4_linear"):
        for model, k in FORWARD:
            config = {"model": model, "k": k, "device": device}
            table.append(Stage(f"train/{data}/{model}{k}", _train(data, model, k), config, {"data": f"data/{data}"}))
    reads = {"data": "data/arm4_uniform"}
    table.append(Stage("train/arm4_uniform/inverse", _train_inverse, {"device": device}, reads))
    reads = {"data": "data/arm4_occluder"}
    table.append(
        Stage("train/arm4_occluder/knnflow1", _train("arm4_occluder", "knnflow", 1), {"device": device}, reads)
    )
    for name, sets in (("table1", ("arm4_uniform", "dual6_uniform")), ("table2", ("arm4_linear",))):
        trained = [f"train/{s}/{m}{k}" for s in sets for m, k in FORWARD]
        table.append(Stage(f"eval/{name}", _evaluate(sets), reads=_same(trained)))
    table.append(Stage("video", _video, reads=_same(f"train/arm4_linear/{t}" for t in VIDEO_MODELS)))
    tracked = ("train/arm4_uniform/inverse", "train/arm4_uniform/knnflow2", "train/arm4_uniform/deconv1")
    reads = _same([*tracked, "data/arm4_smooth"])
    table.append(Stage("track", _track, {"blurs": TRACK_BLURS, "bounded": True}, reads))
    table.append(Stage("occlusion", _occlusion, reads=_same(["train/arm4_occluder/knnflow1"])))
    table.append(Stage("eval/inverse", _inverse_eval, reads=_same(["train/arm4_uniform/inverse"])))
    return table


def _same(names) -> dict[str, str]:
    return {name: name for name in names}


def reproduce(output: str | os.PathLike, settings: ReproduceSettings | None = None, **fields) -> dict:
    """Runs (or resumes) the whole reproduction into ``output``.

    Args:
        output: reproduce's own folder (:class:`perceptcore._io.OwnedFolder`): one with other
            files in it is refused unless ``force``.
        settings: the preset, stages and device; ``fields`` (``preset="tiny"``) set or override them.

    Returns:
        The stage records: each stage's key, config, result, seconds and whether it was cached.
    """
    s = dataclasses.replace(settings, **fields) if settings else ReproduceSettings(**fields)
    p = PRESETS[s.preset]
    if s.preset == "paper" and not torch.cuda.is_available():
        print("[reproduce] the paper preset trains 256 px models for hours each: it is meant for a GPU")
    out = Path(output)
    OwnedFolder(out, "reproduce", ["stages", "report.md", "report.html"], s.force)
    pipe = Pipeline(out, s.stages, s.progress)
    base = {"preset": dataclasses.asdict(p), "perceptcore": version("perceptcore")}
    ctx = Context(s, p)
    for stage in stages(p, s.device):
        keys = {name: pipe.done[read]["key"] for name, read in stage.reads.items()}
        ctx.results[stage.name] = pipe.run(stage.name, {**base, **keys, **stage.config}, partial(stage.run, ctx))

    def report(folder: Path) -> dict:
        tables = {name: ctx.results[f"eval/{name}"] for name in ("table1", "table2")}
        results = [ctx.results[name] for name in ("video", "track", "occlusion", "eval/inverse")]
        write_report(out, s.preset, tables, *results, pipe.done)
        return {"report": str(out / "report.md")}

    # The report always reflects this run's stage times, so it is never cached.
    pipe.run("report", {**base, "time": time.time()}, report)
    return pipe.done


def video_strip(folder: Path, data: str, runs: list[str], device: str) -> dict:
    """Fig. 5b: ground truth and each model along a test trajectory at t = 1, 20, 40, ..."""
    test = open_dataset(data, split="test")
    first = int(test.trajectory[0])
    rows = torch.nonzero(test.trajectory == first).flatten()
    rows = rows[torch.argsort(test.time[rows])]
    shown = rows[np.unique(np.r_[0, np.arange(19, len(rows), 20)])[:8]]
    grid = [("ground truth", test.images(shown).numpy())]
    for run in runs:
        loaded = load_model(run, device="cpu")
        model, config = loaded.model, loaded.config
        grid.append((config.name, to_uint8(model.predict(test.states[shown]))))
    write_png(folder / "strip.png", labelled_grid(grid, scale=grid_scale(test.image_size)))
    return {"strip": str(folder / "strip.png"), "frames": [int(i) for i in (shown - rows[0]).tolist()]}


def _machine() -> list[list[str]]:
    cpu = cpu_name()
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    rows = [
        ["CPU", f"{cpu} ({os.cpu_count()} cores, torch {torch.get_num_threads()} threads)"],
        ["GPU", gpu],
        ["Python", platform.python_version()],
        ["platform", platform.platform()],
    ]
    rows += [[pkg, version(pkg)] for pkg in ("perceptcore", "torch", "numpy", "pybullet", "h5py")]
    return rows


def write_report(
    out: Path, preset: str, tables: dict, strip: dict, tracking: dict, occluded: dict, inverse: dict, done: dict
) -> None:
    r = Report(f"perceptcore reproduction of Lambert et al. (ICRA 2018), preset {preset}")
    r.paragraph(
        "Pixels in [0, 1]. Mean L1: mean |o - ô| over all pixels and channels of all test images. RMS: "
        "sqrt(mean (o - ô)²) per image, averaged over images. Paper numbers are the paper's own, on its "
        "256 px renders of a WAM and a PR2; ours are PyBullet analogues (kuka_iiwa arms) at this preset's "
        "size and training budget."
    )
    _report_table1(r, out, tables["table1"])
    _report_table2(r, tables["table2"], strip)
    r.heading("Inverse model")
    r.table(["Model", *inverse["joint_names"]], [["RMSE (degrees)", *(f"{v:.2f}" for v in inverse["rmse_deg"])]])
    _report_tracking(r, tracking)
    _report_occlusion(r, occluded)
    r.heading("Time per stage")
    r.table(
        ["stage", "seconds", ""],
        [[name, f"{d['seconds']:.0f}", "cached" if d["cached"] else ""] for name, d in done.items()],
    )
    r.heading("Versions and hardware")
    r.table(["", ""], _machine())
    r.write(out)


def _report_table1(r: Report, out: Path, table1: dict) -> None:
    r.heading("Table I: forward models on simulated data (uniform states)")
    header = [
        "Model",
        "arm4 L1",
        "arm4 RMS",
        "paper WAM L1",
        "paper WAM RMS",
        "dual6 L1",
        "dual6 RMS",
        "paper PR2 L1",
        "paper PR2 RMS",
    ]
    ours = {s: {row["model"]: row for row in rows} for s, rows in table1.items()}
    rows = []
    for name in NAMES.values():
        a, d = ours["arm4_uniform"][name], ours["dual6_uniform"][name]
        pa, pd = PAPER_TABLE1["arm4"][name], PAPER_TABLE1["dual6"][name]
        rows.append(
            [
                name,
                f"{a['mean_l1']:.5f}",
                f"{a['rms']:.4f}",
                f"{pa[0]:.5f}",
                f"{pa[1]:.4f}",
                f"{d['mean_l1']:.5f}",
                f"{d['rms']:.4f}",
                f"{pd[0]:.5f}",
                f"{pd[1]:.4f}",
            ]
        )
    r.table(header, rows)
    r.image(
        out / "stages" / "eval" / "table1" / "arm4_uniform" / "grid.png",
        "Fig. 5 analogue, arm4: ground truth, then each model",
    )
    r.image(out / "stages" / "eval" / "table1" / "dual6_uniform" / "grid.png", "Fig. 5 analogue, dual6")


def _report_table2(r: Report, table2: dict, strip: dict) -> None:
    r.heading("Table II: forward models, trajectory protocol (arm4 linear trajectories; the paper's real WAM)")
    linear = {row["model"]: row for row in table2["arm4_linear"]}
    r.table(
        ["Model", "arm4 L1", "arm4 RMS", "paper real WAM L1", "paper real WAM RMS"],
        [
            [
                n,
                f"{linear[n]['mean_l1']:.5f}",
                f"{linear[n]['rms']:.4f}",
                f"{PAPER_TABLE2[n][0]:.5f}",
                f"{PAPER_TABLE2[n][1]:.4f}",
            ]
            for n in NAMES.values()
        ],
    )
    r.image(
        strip["strip"],
        f"Fig. 5b analogue: a test trajectory at frames {', '.join(str(f + 1) for f in strip['frames'])}",
    )


def _report_tracking(r: Report, tracking: dict) -> None:
    r.heading("Tracking (Fig. 7 analogue)")
    names = tracking["joint_names"]
    r.table(
        ["Tracker", *names, *(f"{n} 2nd half" for n in names), "frames/s"],
        [
            [
                s["label"],
                *(f"{v:.2f}" for v in s["rmse_deg"]),
                *(f"{v:.2f}" for v in s["second_half_rmse_deg"]),
                f"{s['fps']:.1f}",
            ]
            for s in tracking["summary"]
        ],
    )
    for png in sorted(Path(tracking["folder"]).glob("trajectory0_*.png")):
        r.image(png, f"trajectory 0: {png.stem.split('_', 1)[1]}")


def _report_occlusion(r: Report, occluded: dict) -> None:
    r.heading("Occlusion detection (Fig. 6 analogue)")
    if occluded["test"] is not None:
        t = occluded["test"]
        r.table(
            ["pairs", "threshold (px)", "slack (px)", "sampling", "precision", "recall", "IoU"],
            [
                [
                    str(occluded["pairs"]),
                    f"{occluded['threshold_px']:g}",
                    str(occluded["slack_px"]),
                    occluded.get("sampling", "bilinear"),
                    f"{t['precision']:.3f}",
                    f"{t['recall']:.3f}",
                    f"{t['iou']:.3f}",
                ]
            ],
        )
    r.image(Path(occluded["folder"]) / "occlusion.png", "rows: o1, o2, predicted (red: occluded at x2), ground truth")
