"""Output files that appear whole or not at all, and the commands' progress bars."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

from tqdm import tqdm

PROGRESS_VARIABLE = "PERCEPTCORE_PROGRESS"  # "always" or "never"; unset: bars where stderr is a terminal


def progress_bar(iterable=None, *, enabled: bool = True, **kwargs) -> tqdm:
    """A tqdm bar on stderr, shown where ``enabled`` and stderr is a terminal; the environment
    variable ``PERCEPTCORE_PROGRESS`` set to ``always`` shows it anywhere (a log file, a pipe),
    ``never`` nowhere (what ``perceptcore --quiet`` sets)."""
    mode = os.environ.get(PROGRESS_VARIABLE, "")
    disable = True if mode == "never" or not enabled else False if mode == "always" else None
    return tqdm(iterable, disable=disable, **kwargs)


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


@contextlib.contextmanager
def results_folder(path: str | os.PathLike) -> Iterator[Path]:
    """Where a command writes its result files: a new folder appears whole (a temporary sibling,
    renamed at the end; its parent must exist); into an existing folder the files go one by one,
    each written atomically, beside what is there."""
    path = Path(path)
    if path.is_dir():
        yield path
        return
    with atomic_folder(path) as tmp:
        yield tmp


OWNER_FILE = ".perceptcore.json"


class OwnedFolder:
    """An output folder that one command (``demo``, ``reproduce``) owns: ``.perceptcore.json``
    in it names the command and the outputs (paths relative to the folder) it writes there. The
    command may run again into a folder it owns and replaces only those outputs. A folder with
    anything else in it is refused unless ``force``, and even then nothing the command does not
    own is touched: a planned output that exists and is not the command's is an error."""

    def __init__(self, folder: str | os.PathLike, command: str, outputs: list[str], force: bool = False) -> None:
        self.folder, self.command, self.outputs = Path(folder), command, list(outputs)
        record = self.folder / OWNER_FILE
        owned: list[str] = []
        if record.is_file():
            try:
                stored = json.loads(record.read_text())
            except (OSError, ValueError):
                stored = {}
            if stored.get("command") == command:
                owned = [str(name) for name in stored.get("outputs", [])]
        foreign = self.folder.is_dir() and not owned and any(self.folder.iterdir())
        if self.folder.exists() and not self.folder.is_dir():
            raise FileExistsError(f"output {str(self.folder)!r} exists and is not a folder")
        if foreign and not force:
            raise FileExistsError(
                f"output folder {str(self.folder)!r} is not empty and was not made by perceptcore "
                f"{command}; choose a new or empty folder, or pass --force (then only {command}'s "
                "own files are written)"
            )
        clashes = [name for name in self.outputs if (self.folder / name).exists() and name not in owned]
        if clashes:
            raise FileExistsError(
                f"{str(self.folder / clashes[0])!r} exists and was not written by perceptcore "
                f"{command}; move it or choose another folder"
            )
        self.folder.mkdir(parents=True, exist_ok=True)
        with atomic_output(record) as tmp:
            tmp.write_text(json.dumps({"command": command, "outputs": self.outputs}, indent=2))

    def clear(self) -> None:
        """Removes the command's outputs from an earlier run, and the folders they leave empty."""
        for name in self.outputs:
            path = self.folder / name
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            elif path.exists() or path.is_symlink():
                path.unlink()
            for parent in Path(name).parents:
                folder = self.folder / parent
                if parent != Path(".") and folder.is_dir() and not any(folder.iterdir()):
                    folder.rmdir()


class FolderInUse(OSError):
    """Another process holds the folder's lock."""


LOCK_NAME = ".lock"


@contextlib.contextmanager
def folder_lock(folder: str | os.PathLike) -> Iterator[Path]:
    """Holds an OS lock (flock) on ``folder`` for as long as the block runs; the system releases
    it when the process ends, however it ends. A second holder gets :class:`FolderInUse` naming
    the first one's process. The folder is made if missing, and removed again at the end if the
    block left nothing in it but the lock."""
    folder = Path(folder)
    made = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / LOCK_NAME
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            if err.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise FolderInUse(f"{str(folder)!r} is in use by process {holder}") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        try:
            yield folder
        finally:
            if made and [p.name for p in folder.iterdir()] == [LOCK_NAME]:
                lock.unlink()
                folder.rmdir()
    finally:
        os.close(fd)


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
