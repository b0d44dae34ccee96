"""Many recordings tracked at once: ``perceptcore track MODEL A.mp4 B.mp4 ... -o OUT/`` tracks
each into its own folder of OUT (named by the recording, ``-2``, ``-3`` ... where two share a
name), one after the other or, with ``--cluster``, a task each on a Dask cluster, and writes one
table across them, ``OUT/summary.csv`` and ``OUT/summary.md``. A recording that fails is a row
with its error; the others are tracked all the same.

Recordings are named as paths, shell patterns (``'runs/*.mp4'``, expanded here, sorted), a list
file ``@LIST`` (a path a line, relative to the list's folder; blank lines and ``#`` comments
skipped), or a folder that holds recordings but no images (its videos, bags and stores).
"""

from __future__ import annotations

import csv
import glob
import io
import os
from collections.abc import Sequence
from functools import partial
from pathlib import Path

from .._io import atomic_output, progress_bar
from ..data.footage import BAG_SUFFIXES, IMAGE_SUFFIXES
from ..settings import SettingError
from .track import TrackSettings, track

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v")
COLUMNS = ("recording", "folder", "status", "frames", "frames_per_s", "method", "reinitialisations", "error")


def _recording_files(folder: Path) -> list[Path]:
    """A folder's recordings (videos, bags, stores) when it holds no images, else none."""
    files = sorted(p for p in folder.iterdir() if p.is_file())
    if any(p.suffix.lower() in IMAGE_SUFFIXES for p in files) or (folder / "metadata.yaml").is_file():
        return []
    return [p for p in files if p.suffix.lower() in (*VIDEO_SUFFIXES, *BAG_SUFFIXES, ".h5", ".hdf5")]


def _listed(path: Path) -> list[Path]:
    if not path.is_file():
        raise FileNotFoundError(f"list of recordings {str(path)!r} does not exist")
    lines = (line.strip() for line in path.read_text().splitlines())
    return [path.parent / line for line in lines if line and not line.startswith("#")]


def is_batch(sources: Sequence[str]) -> bool:
    """Whether SOURCE... names several recordings, or may (a pattern, a list, a folder of them)."""
    if len(sources) != 1:
        return len(sources) > 1
    source = sources[0]
    path = Path(source)
    return source.startswith("@") or glob.has_magic(source) or (path.is_dir() and bool(_recording_files(path)))


def recordings(sources: Sequence[str]) -> list[Path]:
    """The recordings SOURCE... names (see the module docstring), in order, each once."""
    found: list[Path] = []
    for source in sources:
        path = Path(source)
        if source.startswith("@"):
            found += _listed(Path(source[1:]))
        elif glob.has_magic(source):
            matches = sorted(glob.glob(source))
            if not matches:
                raise FileNotFoundError(f"pattern {source!r} matches no recording")
            found += [Path(m) for m in matches]
        elif path.is_dir() and _recording_files(path):
            found += _recording_files(path)
        else:
            found.append(path)
    unique = list(dict.fromkeys(found))
    if not unique:
        raise ValueError("no recordings to track")
    return unique


def folder_names(paths: Sequence[Path]) -> list[str]:
    """Each recording's folder in OUT: its name without the extension, numbered where taken."""
    names: list[str] = []
    for path in paths:
        stem = path.stem if path.suffix else path.name
        name, n = stem, 1
        while name in names:
            n += 1
            name = f"{stem}-{n}"
        names.append(name)
    return names


def _track_into(model: str, settings: TrackSettings, item: tuple[str, str]) -> dict:
    """One recording's task: ``track`` of ``item`` = (source, folder), quietly."""
    source, folder = item
    return track(model, source, folder, settings, progress=False)


def _row(source: Path, folder: str, result) -> dict:
    if isinstance(result, BaseException):
        error = str(result) or type(result).__name__
        return {"recording": str(source), "folder": folder, "status": "failed", "error": error}
    return {
        "recording": str(source),
        "folder": folder,
        "status": "tracked",
        "frames": result["frames"],
        "frames_per_s": round(result["fps"], 2),
        "method": result["method"],
        "reinitialisations": result["reinitialisations"]["count"],
        "error": "",
    }


def table(rows: list[dict]) -> str:
    """The rows as a Markdown table (what ``summary.md`` holds and the command prints)."""
    lines = ["| recording | folder | status | frames | frames/s | method | re-initialisations | error |"]
    lines.append("|---|---|---|---:|---:|---|---:|---|")
    for r in rows:
        cells = [r.get(c, "") for c in COLUMNS]
        lines.append("| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"


def track_batch(
    model: str | os.PathLike,
    sources: Sequence[str],
    output: str | os.PathLike,
    settings: TrackSettings | None = None,
    *,
    cluster: str | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> list[dict]:
    """Tracks every recording SOURCE... names into its own folder of ``output``.

    Args:
        model: a model file.
        sources: recordings, patterns, ``@LIST`` files or folders of recordings.
        output: the folder of the recordings' folders and the summary (made if missing).
        settings: :class:`TrackSettings` for every recording (``truth``, ``camera`` and
            ``sources`` are one recording's, and refused).
        cluster: a Dask scheduler's address or ``local``: a task a recording there; None: one
            after the other in this process.
        workers: the local cluster's processes (with ``local``).
        progress: show a progress bar over the recordings.

    Returns:
        A row per recording (``summary.csv``'s): status ``tracked`` with frames, frames/s,
        method and re-initialisations, or ``failed`` with the error.
    """
    s = settings or TrackSettings()
    for name in ("truth", "camera", "sources"):
        if getattr(s, name):
            raise SettingError(f"`{name}` is one recording's: track several recordings without it")
    paths = recordings(sources)
    out = Path(output)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"output {str(out)!r} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    items = [(str(p), str(out / name)) for p, name in zip(paths, folder_names(paths))]
    run = partial(_track_into, str(model), s)
    if cluster is None:
        results = []
        for item in progress_bar(items, unit="recording", desc="track", enabled=progress):
            try:
                results.append(run(item))
            except Exception as err:  # reported in its row; the others go on
                results.append(err)
    else:
        from ..cluster import run_each

        results = run_each(run, items, address=cluster, workers=workers, progress=progress, unit="recording")
    rows = [_row(p, Path(folder).name, r) for p, (_, folder), r in zip(paths, items, results)]
    _write_summary(out, rows)
    return rows


def _write_summary(out: Path, rows: list[dict]) -> None:
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows({c: r.get(c, "") for c in COLUMNS} for r in rows)
    for name, content in (("summary.csv", text.getvalue()), ("summary.md", table(rows))):
        with atomic_output(out / name) as tmp:
            tmp.write_text(content)
