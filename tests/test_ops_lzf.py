"""The store's deterministic LZF compressor, checked against HDF5's own lzf filter (h5py's
liblzf) as the decompressor: every chunk written compressed must read back exactly."""

import h5py
import numpy as np
import pytest

from perceptcore.ops import lzf_compress


def _cases():
    rng = np.random.default_rng(0)
    ramp = np.arange(20000, dtype=np.uint8)
    yield "zeros", np.zeros(50000, np.uint8)
    yield "ramp", ramp
    yield "noise", rng.integers(0, 256, 5000, dtype=np.uint8)
    yield "few values", rng.integers(0, 3, 30000, dtype=np.uint8)
    yield "long runs", np.repeat(rng.integers(0, 256, 40, dtype=np.uint8), rng.integers(1, 900, 40))
    # Repeats at distances around LZF's 8192-byte window.
    block = rng.integers(0, 256, 8190, dtype=np.uint8)
    yield "window edge", np.concatenate([block, block[:100], rng.integers(0, 256, 3, dtype=np.uint8), block])
    yield "tiny", np.array([7, 7, 7], np.uint8)
    yield "image", np.clip(np.add.outer(np.arange(64), np.arange(64 * 3)) // 3, 0, 255).astype(np.uint8).ravel()


@pytest.mark.parametrize("name, data", list(_cases()), ids=[c[0] for c in _cases()])
def test_hdf5_lzf_filter_reads_what_we_write(tmp_path, name, data):
    packed = lzf_compress(data)
    assert packed == lzf_compress(data.copy()), "deterministic"
    with h5py.File(tmp_path / "c.h5", "w") as f:
        ds = f.create_dataset("x", (1, data.size), np.uint8, chunks=(1, data.size), compression="lzf")
        if packed is None:
            ds.id.write_direct_chunk((0, 0), data.tobytes(), filter_mask=1)
        else:
            assert len(packed) < data.size
            ds.id.write_direct_chunk((0, 0), packed)
    with h5py.File(tmp_path / "c.h5") as f:
        np.testing.assert_array_equal(f["x"][0], data)
    if name in ("zeros", "ramp", "long runs", "image"):
        assert packed is not None and len(packed) < data.size / 4
    if name == "noise":
        assert packed is None


def test_rejects_other_dtypes():
    with pytest.raises(TypeError, match="uint8"):
        from perceptcore import _core

        _core.lzf_compress(np.zeros(10, np.float32))
