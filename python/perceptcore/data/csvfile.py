"""Numeric columns of a CSV picked by header name, with errors that name the file, the line and
the column (the video importer's joint log, prediction's states)."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

import numpy as np


def read_columns(path: str | os.PathLike, columns: list[str], what: str = "CSV") -> np.ndarray:
    """float64 [rows, len(columns)]; blank lines are skipped. ``what`` names the file in errors."""
    name = str(path)
    if not Path(path).is_file():
        raise FileNotFoundError(f"{what} {name!r} does not exist")
    try:
        return _read(path, columns, what)
    except UnicodeDecodeError:
        raise ValueError(f"{what} {name!r} is not UTF-8 text") from None


def _read(path: str | os.PathLike, columns: list[str], what: str) -> np.ndarray:
    name = str(path)
    with open(path, newline="", encoding="utf-8-sig") as f:  # -sig: a byte-order mark is not part of the header
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            raise ValueError(f"{what} {name!r} is empty")
        header = [h.strip() for h in header]
        missing = [c for c in columns if c not in header]
        if missing:
            raise ValueError(
                f"{what} {name!r} has no column {', '.join(map(repr, missing))}; its columns: {', '.join(header)}"
            )
        picked = [header.index(c) for c in columns]
        rows = []
        for line, row in enumerate(reader, start=2):
            if not any(v.strip() for v in row):
                continue
            try:
                values = [float(row[c]) for c in picked]
            except (ValueError, IndexError):
                raise ValueError(f"{what} {name!r}, line {line}: not a number in column {', '.join(columns)}") from None
            bad = [c for c, v in zip(columns, values) if not math.isfinite(v)]
            if bad:
                raise ValueError(f"{what} {name!r}, line {line}: {', '.join(bad)} is NaN or infinite")
            rows.append(values)
    if not rows:
        raise ValueError(f"{what} {name!r} has a header but no rows")
    return np.array(rows)
