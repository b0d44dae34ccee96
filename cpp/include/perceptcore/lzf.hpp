// A deterministic LZF compressor for the dataset store's chunks. HDF5's lzf filter (h5py's
// bundled liblzf) leaves its hash table uninitialised, so the same frame can compress to
// different (valid) bytes from run to run; this writer starts from an empty table, so a dataset
// made twice is the same file byte for byte. Its output is standard LZF, which any reader's lzf
// filter decompresses.
#pragma once

#include <cstddef>
#include <cstdint>

namespace perceptcore {

// Compresses n bytes into out (capacity bytes). Returns the compressed size, or 0 if the
// output would not fit in capacity (the caller then stores the chunk uncompressed).
std::size_t lzf_compress(const std::uint8_t* in, std::size_t n, std::uint8_t* out,
                         std::size_t capacity);

}  // namespace perceptcore
