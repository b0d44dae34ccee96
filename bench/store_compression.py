"""The store's image compression: write speed, read speed and size per codec (a benchmark).

Copies the images (and masks, where the store has them) of a store into a new HDF5 file per
codec, one frame per chunk as the store keeps them, and times: writing all frames, reading them
all in order, and reading 2048 frames at random, one at a time (as training's batches do), each
frame read as ``PerceptDataset.images`` reads it. The anchor is the store's codec, gzip at level
4 (``perceptcore.data.store.FRAMES``); the ratios are its time / the codec's (> 1: the codec is
faster) and the codec's size / its size. LZF is h5py's own filter (which other HDF5 tools lack);
Blosc and Zstd come from ``hdf5plugin``, which registers them with h5py.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import h5py
import hdf5plugin
import numpy as np

from perceptcore.data.store import FRAMES

CODECS = {
    "gzip 4 (the store's)": FRAMES,
    "lzf (h5py)": {"compression": "lzf"},
    "gzip 1": {"compression": "gzip", "compression_opts": 1},
    "zstd 1 (Blosc)": dict(hdf5plugin.Blosc(cname="zstd", clevel=1, shuffle=hdf5plugin.Blosc.SHUFFLE)),
    "lz4 (Blosc)": dict(hdf5plugin.Blosc(cname="lz4", clevel=5, shuffle=hdf5plugin.Blosc.SHUFFLE)),
    "zstd 3": dict(hdf5plugin.Zstd(clevel=3)),
}


def write(path: Path, arrays: dict[str, np.ndarray], codec: str) -> float:
    start = time.perf_counter()
    with h5py.File(path, "w") as f:
        for name, frames in arrays.items():
            ds = f.create_dataset(name, frames.shape, frames.dtype, chunks=(1, *frames.shape[1:]), **CODECS[codec])
            for i in range(0, len(frames), 256):
                ds[i : i + 256] = frames[i : i + 256]
    return time.perf_counter() - start


def read(path: Path, rows: np.ndarray) -> float:
    start = time.perf_counter()
    with h5py.File(path, "r") as f:
        images = f["images"]
        out = np.empty(images.shape[1:], images.dtype)
        for row in rows:
            images.read_direct(out, np.s_[row])
    return time.perf_counter() - start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="a store (its images and masks are copied)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    with h5py.File(args.data, "r") as f:
        arrays = {name: f[name][()] for name in ("images", "masks") if name in f}
    n = len(arrays["images"])
    random_rows = np.random.default_rng(0).integers(0, n, 2048)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for codec in CODECS:
            path = Path(tmp) / "copy.h5"
            seconds = write(path, arrays, codec)
            results.append(
                {
                    "codec": codec,
                    "write_s": seconds,
                    "size_mb": path.stat().st_size / 1e6,
                    "read_all_s": read(path, np.arange(n)),
                    "read_random_s": read(path, random_rows),
                }
            )
            path.unlink()
    anchor = results[0]
    print(f"\n{n} frames of {args.data} ({', '.join(arrays)}), one frame per chunk\n")
    print(
        "| codec | size (MB) | size ratio | write (s) | write speed-up | read all (s) | read speed-up "
        "| 2048 random (s) | random speed-up |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in results:
        print(
            f"| {r['codec']} | {r['size_mb']:.1f} | {r['size_mb'] / anchor['size_mb']:.2f} | {r['write_s']:.2f} | "
            f"{anchor['write_s'] / r['write_s']:.2f}x | {r['read_all_s']:.2f} | {anchor['read_all_s'] / r['read_all_s']:.2f}x | "
            f"{r['read_random_s']:.3f} | {anchor['read_random_s'] / r['read_random_s']:.2f}x |"
        )
    if args.json is not None:
        args.json.write_text(json.dumps({"data": str(args.data), "frames": n, "rows": results}, indent=2))


if __name__ == "__main__":
    main()
