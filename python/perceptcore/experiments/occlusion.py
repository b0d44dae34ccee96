"""The occlusion experiment (``perceptcore occlusion``): the paper's Fig. 6, and a benchmark it
did not have.

Pairs (x1, x2): x1 a frame of the split, x2 one of its 10 nearest states in the data's
reference split (another trajectory), drawn at random: the moves the forward model learnt
flows for. The symmetry threshold, the round trip's slack (0 or 1 pixel) and how the back flow
is read (bilinear or at the nearest pixel, see :func:`perceptcore.occlusion.symmetry_error`)
are tuned on val pairs (the best IoU on a grid) and applied to test pairs. Where the data came
from ``perceptcore data generate``, the simulator gives ground truth
(:mod:`perceptcore.data.visibility`) and the experiment reports precision, recall and IoU of
the occluded robot pixels, pooled over the test pairs. It also runs the same detector on the
simulator's true flows (:func:`perceptcore.data.visibility.true_flow`), its settings tuned
alike: what a perfect flow network would score, which tells the detector's own limit from
the forward model's.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .._io import progress_bar, results_folder, write_png, write_results
from ..commands.figures import grid_scale, labelled_grid
from ..data import open as open_dataset
from ..data.scenes import renderer_for
from ..models.checkpoint import load_model
from ..models.forward import KNNFlow
from ..occlusion import SAMPLINGS, flow_between, round_trip_errors
from ..ops import NeighborIndex
from ..settings import OnDevice, SettingError, check_at_least, seed_setting, setting, size_text
from ..training.loop import resolve_device

THRESHOLDS = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0)
SLACKS = (0, 1)
SETTINGS = [(m, s) for m in SAMPLINGS for s in SLACKS]  # every (back-flow sampling, slack) the tuning tries
MOVING = 0.5  # flow length (pixels) that marks a robot pixel where the store has no masks


def state_pairs(store, split: str, count: int, rng: np.random.Generator, neighbours: int = 10) -> list[tuple[int, int]]:
    """(frame of ``split``, frame of the reference split) index pairs into the file: ``count``
    frames evenly spaced over the split, each with one of its ``neighbours`` nearest reference
    states (another trajectory) drawn at random."""
    frames = open_dataset(store.path, split=split)
    if len(frames) == 0:
        raise ValueError(f"split {split!r} of {str(store.path)!r} is empty")
    pool = open_dataset(store.path, split="reference") if "reference" in store.splits else frames
    index = NeighborIndex(pool.states.float(), pool.trajectory)
    chosen = np.unique(np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(np.int64))
    near, _ = index.query(frames.states[chosen].float(), neighbours, exclude=frames.trajectory[chosen])
    pairs = []
    for row, candidates in zip(chosen, near.numpy()):
        candidates = candidates[candidates >= 0]
        if len(candidates):
            pairs.append((int(frames.indices[row]), int(pool.indices[rng.choice(candidates)])))
    return pairs


def round_trip_table(
    f12: torch.Tensor, f21: torch.Tensor, settings: list[tuple[str, int]]
) -> dict[tuple[str, int], np.ndarray]:
    """Symmetry error [S, S] for each (sampling, slack) of ``settings``."""
    out = {}
    for sampling in sorted({m for m, _ in settings}):
        slacks = tuple(s for m, s in settings if m == sampling)
        out.update({(sampling, s): e.numpy() for s, e in round_trip_errors(f12, f21, slacks, sampling).items()})
    return out


def _evaluate_pairs(
    model: KNNFlow, store, renderer, pairs, settings: list[tuple[str, int]], desc: str, progress: bool
) -> list[dict]:
    """Symmetry error (for each (sampling, slack) of ``settings``), robot pixels and (with a
    simulator) true occlusion and the symmetry error of the true flows, of each pair (``store``
    holds the whole file, so a frame's index in the file is its item)."""
    states = store.states
    out = []
    for i1, i2 in progress_bar(pairs, desc=desc, unit="pair", enabled=progress):
        x1, x2 = states[i1].numpy(), states[i2].numpy()
        t1, t2 = torch.from_numpy(x1), torch.from_numpy(x2)
        flows = flow_between(model, t1, t2), flow_between(model, t2, t1)
        item = {"i1": i1, "i2": i2, "error": round_trip_table(*flows, settings)}
        if renderer is not None:
            from ..data.visibility import carry, true_flow

            x1, x2 = x1.astype(np.float64), x2.astype(np.float64)
            item["robot"], item["truth"], f12 = carry(renderer, x1, x2)
            f21 = true_flow(renderer, x2, x1)
            item["oracle_error"] = round_trip_table(torch.from_numpy(f12), torch.from_numpy(f21), settings)
        elif store.has_masks:
            item["robot"] = store[i1]["mask"].numpy() == 1
        else:
            item["robot"] = flow_between(model, x1, x2).norm(dim=0).numpy() > MOVING
        out.append(item)
    return out


def scores(
    items: list[dict], threshold: float, slack: int = 0, error: str = "error", sampling: str = "bilinear"
) -> dict:
    """Precision, recall and IoU of predicted against true occluded robot pixels, pooled;
    ``error`` "oracle_error" scores the detector on the true flows."""
    tp = fp = fn = 0
    for item in items:
        predicted = item["robot"] & (item[error][sampling, slack] > threshold)
        truth = item["truth"]
        tp += int((predicted & truth).sum())
        fp += int((predicted & ~truth).sum())
        fn += int((~predicted & truth).sum())
    return {
        "threshold_px": threshold,
        "slack_px": slack,
        "sampling": sampling,
        "precision": tp / max(tp + fp, 1),
        "recall": tp / max(tp + fn, 1),
        "iou": tp / max(tp + fp + fn, 1),
        "true_occluded_pixels": tp + fn,
        "predicted_occluded_pixels": tp + fp,
    }


def overlay(image: np.ndarray, robot: np.ndarray, occluded: np.ndarray) -> np.ndarray:
    """o1 with occluded robot pixels red and visible ones green (half blended)."""
    out = image.astype(np.float32)
    colour = np.zeros_like(out)
    colour[robot & ~occluded] = (0, 200, 0)
    colour[robot & occluded] = (230, 0, 0)
    out[robot] = 0.35 * out[robot] + 0.65 * colour[robot]
    return out.round().astype(np.uint8)


@dataclass(frozen=True)
class OcclusionSettings(OnDevice):
    """What ``perceptcore occlusion`` scores: how many state pairs, and the detector's threshold,
    slack and back-flow sampling (each tuned on val pairs unless given)."""

    pairs: int = setting(200, "state pairs from each of val and test")
    threshold: float | None = setting(None, "symmetry threshold in pixels (default: tuned on val)")
    slack: int | None = setting(
        None, "pixels of slack in the flow round trip, 0 for the paper's exact check (default: 0 or 1, tuned on val)"
    )
    sampling: str | None = setting(
        None, "how the back flow is read where a pixel lands (default: either, tuned on val)", choices=SAMPLINGS
    )
    seed: int = seed_setting("the state pairs")

    def __post_init__(self) -> None:
        super().__post_init__()
        check_at_least(self, 1, "pairs")
        if self.slack is not None and (self.slack < 0 or self.slack != int(self.slack)):
            raise SettingError(f"`slack` must be a whole number of pixels >= 0, got {self.slack}")
        if self.sampling is not None and self.sampling not in SAMPLINGS:
            raise SettingError(f"`sampling` must be one of {', '.join(SAMPLINGS)}, got {self.sampling!r}")


def occlusion_experiment(
    forward_run: str | os.PathLike,
    data: str | os.PathLike,
    output: str | os.PathLike,
    settings: OcclusionSettings | None = None,
    *,
    figure_rows: int = 6,
    progress: bool = True,
    **fields,
) -> dict:
    """Tunes the threshold, slack and sampling on val pairs (each unless given), scores test
    pairs, writes ``results.md``, ``results.json`` and ``occlusion.png`` (rows: o1, o2,
    prediction on o1, truth on o1).

    Args:
        forward_run: a k-NN-FLOW run folder.
        data: a store with val, test and reference splits (simulated, for the truth).
        output: the folder to write.
        settings: the pairs and the detector; ``fields`` (``pairs=50``) set or override them.
        figure_rows: test pairs shown in the figure.
        progress: show progress bars.

    Returns:
        The results: the chosen detector, the val tuning, the test scores.
    """
    s = dataclasses.replace(settings, **fields) if settings else OcclusionSettings(**fields)
    loaded = load_model(forward_run, device=resolve_device(s.device))
    model, config = loaded.model, loaded.config
    if not isinstance(model, KNNFlow):
        raise ValueError(f"run {str(forward_run)!r} is {config.name}: occlusion detection needs a k-NN-FLOW model")
    store = open_dataset(data)
    if config.camera not in (None, store.camera):
        raise ValueError(
            f"run {str(forward_run)!r} learnt camera {config.camera!r}; occlusion is scored against the "
            f"simulator from {str(data)!r}'s first camera"
        )
    if store.states.shape[1] != model.dof or store.image_size != model.image_size:
        raise ValueError(
            f"{str(data)!r} has {store.states.shape[1]} joints and {size_text(store.image_size)} images; the "
            f"model takes {model.dof} joints and {size_text(model.image_size)}"
        )
    renderer = renderer_for(store.attrs)
    try:
        test, detector, tuning, oracle = _score_pairs(model, store, renderer, s, progress)
    finally:
        if renderer is not None:
            renderer.close()
    threshold, slack, sampling = detector
    truth = renderer is not None
    results = {
        "forward": str(forward_run),
        "model": config.name,
        "data": str(data),
        "pairs": len(test),
        "threshold_px": threshold,
        "slack_px": slack,
        "sampling": sampling,
        "tuning_on_val": tuning,
        "test": scores(test, threshold, slack, sampling=sampling) if truth else None,
        "true_flow_test": oracle,
    }
    with results_folder(output) as out:
        figure = _figure(store, test, detector, truth, figure_rows)
        write_png(out / "occlusion.png", labelled_grid(figure, scale=grid_scale(model.image_size)))
        write_results(out, "results", results, results_markdown(results))
    return results


def _score_pairs(model, store, renderer, s: OcclusionSettings, progress: bool) -> tuple:
    """(the test pairs' errors, the detector (threshold, slack, sampling), the val tuning, the
    true flow's scores on test): tuned on val pairs where the simulator gives the truth."""
    rng = np.random.default_rng(s.seed)
    truth = renderer is not None
    threshold = s.threshold
    samplings = SAMPLINGS if truth and s.sampling is None else (s.sampling or "bilinear",)
    slacks = SLACKS if truth and s.slack is None else (0 if s.slack is None else int(s.slack),)
    chosen = [(m, k) for m in samplings for k in slacks]
    sampling, slack = chosen[0]  # unless tuned below
    tried = sorted(set(chosen) | set(SETTINGS)) if truth else chosen  # the true flows are tuned over all
    test = _evaluate_pairs(
        model, store, renderer, state_pairs(store, "test", s.pairs, rng), tried, "test pairs", progress
    )
    tuning, oracle = [], None
    if truth:
        val_pairs = state_pairs(store, "val", s.pairs, rng)
        val = _evaluate_pairs(model, store, renderer, val_pairs, tried, "val pairs", progress)
        best = max(
            (scores(val, t, k, "oracle_error", m) for m, k in SETTINGS for t in THRESHOLDS), key=lambda r: r["iou"]
        )
        oracle = scores(test, best["threshold_px"], best["slack_px"], "oracle_error", best["sampling"])
        if threshold is None or len(chosen) > 1:
            thresholds = THRESHOLDS if threshold is None else (threshold,)
            tuning = [scores(val, t, k, sampling=m) for m, k in chosen for t in thresholds]
            best = max(tuning, key=lambda r: r["iou"])
            threshold, sampling, slack = best["threshold_px"], best["sampling"], best["slack_px"]
    threshold = 1.0 if threshold is None else float(threshold)
    return test, (threshold, slack, sampling), tuning, oracle


def _figure(store, test: list[dict], detector: tuple, truth: bool, rows: int) -> list[tuple[str, np.ndarray]]:
    """The figure's columns over the test pairs with the most occluded robot pixels (truth where known)."""
    threshold, slack, sampling = detector

    def predicted(it: dict) -> np.ndarray:
        return it["robot"] & (it["error"][sampling, slack] > threshold)

    def shown_first(it: dict) -> int:
        return int(it["truth"].sum()) if truth else int(predicted(it).sum())

    columns = {"o1": [], "o2": [], "predicted": [], "truth": []}
    for it in sorted(test, key=shown_first, reverse=True)[:rows]:
        o1, o2 = store.images([it["i1"], it["i2"]]).numpy()
        columns["o1"].append(o1)
        columns["o2"].append(o2)
        columns["predicted"].append(overlay(o1, it["robot"], predicted(it)))
        if truth:
            columns["truth"].append(overlay(o1, it["robot"], it["truth"]))
    return [(name, np.stack(v)) for name, v in columns.items() if v]


def results_markdown(results: dict) -> str:
    lines = [
        f"Occlusion detection with {results['model']} on {Path(results['data']).name}: {results['pairs']} test "
        f"pairs, symmetry threshold {results['threshold_px']:g} px, slack {results['slack_px']} px, "
        f"{results['sampling']} sampling of the back flow",
        "",
    ]
    if results["test"] is None:
        lines.append("No ground truth: the data was not rendered by the simulator.")
        return "\n".join(lines) + "\n"
    t = results["test"]
    lines += [
        "| precision | recall | IoU | true occluded px | predicted occluded px |",
        "|---:|---:|---:|---:|---:|",
        f"| {t['precision']:.3f} | {t['recall']:.3f} | {t['iou']:.3f} | {t['true_occluded_pixels']} | "
        f"{t['predicted_occluded_pixels']} |",
    ]
    o = results.get("true_flow_test")
    if o is not None:
        lines += [
            "",
            f"The same detector on the simulator's true flows (threshold {o['threshold_px']:g} px, slack "
            f"{o['slack_px']} px, {o['sampling']} sampling, tuned on val): precision {o['precision']:.3f}, "
            f"recall {o['recall']:.3f}, "
            f"IoU {o['iou']:.3f}, {o['predicted_occluded_pixels']} predicted occluded px.",
        ]
    if results["tuning_on_val"]:
        lines += [
            "",
            "Tuning on val pairs:",
            "",
            "| sampling | slack (px) | threshold (px) | precision | recall | IoU |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        lines += [
            f"| {s['sampling']} | {s['slack_px']} | {s['threshold_px']:g} | {s['precision']:.3f} | {s['recall']:.3f} | "
            f"{s['iou']:.3f} |"
            for s in results["tuning_on_val"]
        ]
    return "\n".join(lines) + "\n"
