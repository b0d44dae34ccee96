"""Output files that appear whole or not at all."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path


def temporary_beside(path: str | os.PathLike) -> Path:
    """A temporary name in ``path``'s folder (so that a rename into place is atomic), ending in
    ``path``'s extension (OpenCV picks the format by it), after checking that ``path`` can be
    written there."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"output {str(path)!r} is a directory")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"output folder {str(path.parent)!r} does not exist")
    return path.with_name(f".{path.name}.{os.getpid()}.tmp{path.suffix}")


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary path beside ``path``; on success it is renamed to ``path``, on any
    exception (KeyboardInterrupt included) it is removed, so no half-written file is left."""
    tmp = temporary_beside(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike, *, replace: bool = False) -> Iterator[Path]:
    """Yields a temporary folder beside ``path``; on success it is renamed to ``path``, on any
    exception (KeyboardInterrupt included) it is removed with what it holds. An existing
    ``path`` is an error unless ``replace`` allows it, and is then swapped out only at the end."""
    path = Path(path)
    if path.exists() and not (replace and path.is_dir()):
        raise FileExistsError(f"output {str(path)!r} already exists")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"output folder {str(path.parent)!r} does not exist")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    old = path.with_name(f".{path.name}.{os.getpid()}.old")
    try:
        yield tmp
        if path.exists():
            os.replace(path, old)
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)


def write_png(path: str | os.PathLike, rgb) -> Path:
    """Writes an RGB uint8 [H, W, 3] array as a PNG, atomically."""
    import cv2

    ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("OpenCV could not encode the PNG")
    with atomic_output(path) as tmp:
        tmp.write_bytes(png.tobytes())
    return Path(path)


def write_results(folder: str | os.PathLike, stem: str, payload: dict, markdown: str) -> None:
    """``folder/stem.json`` (the payload) and ``folder/stem.md`` (its table), each atomically."""
    folder = Path(folder)
    with atomic_output(folder / f"{stem}.json") as tmp:
        tmp.write_text(json.dumps(payload, indent=2))
    with atomic_output(folder / f"{stem}.md") as tmp:
        tmp.write_text(markdown)
