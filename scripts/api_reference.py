"""Writes docs/api.md, the reference of perceptcore's public Python API, from the docstrings,
signatures and dataclass fields of the code itself (tests/test_api_reference.py checks that the
page in the tree is what this script writes now).

    python scripts/api_reference.py            # rewrite docs/api.md
    python scripts/api_reference.py --check    # exit 1 if docs/api.md is out of date
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import inspect
import sys
from pathlib import Path

PAGE = Path(__file__).resolve().parent.parent / "docs" / "api.md"

# (section, module, names): what a user of the package calls.
SECTIONS = [
    ("Model files and tracking", "perceptcore", ["load", "PerceptModel", "Tracker", "Estimate"]),
    ("The store", "perceptcore.data", ["open", "PerceptDataset", "StoreWriter", "info"]),
    ("", "perceptcore.data.store", ["Camera"]),
    ("Simulated data", "perceptcore.data.sim", ["generate", "GenerateSettings"]),
    ("Importers", "perceptcore.data.pairing", ["ImportSettings", "LogImportSettings"]),
    ("", "perceptcore.data.lerobot", ["import_lerobot", "LeRobotSettings", "LeRobotDataset"]),
    ("", "perceptcore.data.rosbag", ["import_rosbags", "RosbagSettings"]),
    ("", "perceptcore.data.video", ["import_video", "VideoSettings"]),
    ("", "perceptcore.data.preview", ["preview", "PreviewSettings"]),
    ("Stores made in shards", "perceptcore.data.shards", ["Shard", "merge", "ShardedStore"]),
    ("", "perceptcore.cluster", ["make_in_shards", "run_each", "connect"]),
    (
        "Models",
        "perceptcore.models",
        [
            "ForwardModel",
            "KNNFlow",
            "Deconv",
            "CGAN",
            "NearestNeighbor",
            "ReferenceSet",
            "InverseCNN",
            "load_model",
            "Run",
            "build_forward",
            "build_inverse",
        ],
    ),
    (
        "Configs",
        "perceptcore.models",
        [
            "RunConfig",
            "ForwardModelConfig",
            "InverseModelConfig",
            "TrainOptions",
            "TrunkConfig",
            "InverseConfig",
            "trunk_preset",
            "inverse_preset",
        ],
    ),
    ("Training", "perceptcore.training.forward", ["train_forward", "ForwardSettings"]),
    ("", "perceptcore.training.inverse", ["train_inverse", "InverseSettings"]),
    ("Evaluation", "perceptcore.training.loop", ["EvalSettings"]),
    ("", "perceptcore.training.inverse", ["evaluate_inverse"]),
    ("", "perceptcore.commands.eval_forward", ["evaluate_forward", "EvalForwardSettings"]),
    ("Model files from runs", "perceptcore.commands.export", ["export_model", "ExportSettings"]),
    ("Tracking footage", "perceptcore.commands.track", ["track", "track_footage", "TrackSettings"]),
    ("", "perceptcore.commands.track_batch", ["track_batch", "recordings"]),
    ("", "perceptcore.commands.align", ["align", "AlignSettings"]),
    ("Prediction", "perceptcore.commands.predict", ["predict_video", "PredictSettings"]),
    ("The paper's experiments", "perceptcore.experiments.eval_tracking", ["track_experiment", "TrackingSettings"]),
    ("", "perceptcore.experiments.occlusion", ["occlusion_experiment", "OcclusionSettings"]),
    ("", "perceptcore.experiments.reproduce", ["reproduce", "ReproduceSettings"]),
    ("", "perceptcore.experiments.demo", ["run_demo", "DemoSettings"]),
    (
        "Filters",
        "perceptcore.tracking",
        ["InverseTracker", "ForwardEKF", "HybridTracker", "PixelNoise", "fit_pixel_noise"],
    ),
    (
        "Viewer",
        "perceptcore.viewer",
        ["view", "ViewSettings", "open_target", "ModelTarget", "TrackTarget", "ViewerServer"],
    ),
    ("Operators", "perceptcore.ops", ["NeighborIndex", "warp", "warp_jvp", "kalman_update"]),
    (
        "Settings",
        "perceptcore.settings",
        ["setting", "SettingError", "add_arguments", "from_args", "to_dict", "from_dict"],
    ),
]


def _annotation(annotation) -> str:
    if annotation is inspect.Parameter.empty:
        return ""
    return annotation if isinstance(annotation, str) else inspect.formatannotation(annotation)


def _signature(obj) -> str:
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return "(...)"
    parts, star = [], False
    for p in sig.parameters.values():
        if p.name == "self":
            continue
        if p.kind is p.KEYWORD_ONLY and not star:
            parts.append("*")
            star = True
        text = {p.VAR_POSITIONAL: "*", p.VAR_KEYWORD: "**"}.get(p.kind, "") + p.name
        star = star or p.kind is p.VAR_POSITIONAL
        if p.annotation is not p.empty:
            text += f": {_annotation(p.annotation)}"
        if p.default is not p.empty:
            text += " = " + ("MISSING" if p.default is dataclasses.MISSING else repr(p.default))
        parts.append(text)
    returns = f" -> {_annotation(sig.return_annotation)}" if sig.return_annotation is not sig.empty else ""
    return f"({', '.join(parts)}){returns}"


def _doc(obj) -> str:
    return inspect.cleandoc(obj.__doc__) if obj.__doc__ else ""


def _fields(cls) -> list[str]:
    rows = ["| field | type | default | meaning |", "|---|---|---|---|"]
    for field in dataclasses.fields(cls):
        if field.default is not dataclasses.MISSING:
            default = f"`{field.default!r}`"
        elif field.default_factory is not dataclasses.MISSING:
            default = f"`{field.default_factory()!r}`"
        else:
            default = "required"
        meaning = field.metadata.get("help", "").replace("|", "\\|")
        cells = [f"`{field.name}`", f"`{_annotation(field.type)}`", default]
        rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + f" | {meaning} |")
    return rows


def _members(cls) -> list[str]:
    lines = []
    for name, member in cls.__dict__.items():
        if name.startswith("_") or not getattr(member, "__doc__", None):
            continue
        if isinstance(member, property):
            lines += [f"- **`.{name}`** (property): {_doc(member.fget).splitlines()[0]}"]
        elif isinstance(member, staticmethod | classmethod):
            func = member.__func__
            lines += [f"- **`.{name}{_signature(func)}`**", "", _indent(_doc(func)), ""]
        elif inspect.isfunction(member):
            lines += [f"- **`.{name}{_signature(member)}`**", "", _indent(_doc(member)), ""]
    return lines


def _indent(text: str) -> str:
    return "\n".join(f"  {line}" if line else "" for line in text.splitlines())


def _entry(module: str, name: str) -> list[str]:
    obj = getattr(importlib.import_module(module), name)
    if inspect.isclass(obj):
        lines = [f"### class `{module}.{name}`", ""]
        if not dataclasses.is_dataclass(obj):
            lines += [f"`{name}{_signature(obj)}`", ""]
        lines += [_doc(obj), ""]
        if dataclasses.is_dataclass(obj):
            lines += [*_fields(obj), ""]
        members = _members(obj)
        return lines + (members + [""] if members else [])
    return [f"### `{module}.{name}{_signature(obj)}`", "", _doc(obj), ""]


def render() -> str:
    lines = [
        "# Python API reference",
        "",
        "Generated from the docstrings, signatures and dataclass fields by `python "
        "scripts/api_reference.py`; the command line's flags are derived from the same settings "
        "classes (`perceptcore COMMAND --help`).",
        "",
    ]
    for section, module, names in SECTIONS:
        if section:
            lines += [f"## {section}", ""]
        for name in names:
            lines += _entry(module, name)
    text = "\n".join(lines)
    while "\n\n\n" in text:
        text = text.replace("\n\n\n", "\n\n")
    return text.rstrip() + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if docs/api.md is not what would be written")
    args = parser.parse_args()
    text = render()
    if args.check:
        if PAGE.read_text() != text:
            print(f"{PAGE} is out of date: run python scripts/api_reference.py", file=sys.stderr)
            return 1
        return 0
    PAGE.write_text(text)
    print(f"wrote {PAGE} ({len(text)} characters)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
