// LZF stream format: a control byte c < 32 is followed by c + 1 literal bytes; otherwise
// L = c >> 5 (and, when L == 7, L += the next byte) gives a back reference of L + 2 bytes at
// distance ((c & 31) << 8 | next byte) + 1 behind the current output position.
#include "perceptcore/lzf.hpp"

#include <algorithm>
#include <cstring>
#include <vector>

namespace perceptcore {

namespace {

constexpr std::size_t kHashBits = 14;
constexpr std::size_t kMaxOffset = 1 << 13;   // distances 1 .. 8192
constexpr std::size_t kMaxMatch = 264;        // 2 + 7 + 255
constexpr std::size_t kMaxLiterals = 32;

inline std::uint32_t hash3(const std::uint8_t* p) {
  const std::uint32_t v = (std::uint32_t(p[0]) << 16) | (std::uint32_t(p[1]) << 8) | p[2];
  return (v * 2654435761u) >> (32 - kHashBits);
}

}  // namespace

std::size_t lzf_compress(const std::uint8_t* in, std::size_t n, std::uint8_t* out,
                         std::size_t capacity) {
  // Positions + 1 of the last occurrence of each 3-byte hash; 0 means none.
  std::vector<std::uint32_t> table(std::size_t(1) << kHashBits, 0);
  std::size_t op = 0, literal_start = 0, ip = 0;
  auto flush_literals = [&](std::size_t end) {
    while (literal_start < end) {
      const std::size_t count = std::min(end - literal_start, kMaxLiterals);
      if (op + 1 + count > capacity) return false;
      out[op++] = static_cast<std::uint8_t>(count - 1);
      std::memcpy(out + op, in + literal_start, count);
      op += count;
      literal_start += count;
    }
    return true;
  };
  while (ip + 2 < n) {
    const std::uint32_t h = hash3(in + ip);
    const std::size_t candidate = table[h];
    table[h] = static_cast<std::uint32_t>(ip + 1);
    if (candidate != 0 && ip - (candidate - 1) <= kMaxOffset &&
        std::memcmp(in + candidate - 1, in + ip, 3) == 0) {
      const std::size_t ref = candidate - 1;
      const std::size_t limit = std::min(n - ip, kMaxMatch);
      std::size_t length = 3;
      while (length < limit && in[ref + length] == in[ip + length]) ++length;
      if (!flush_literals(ip)) return 0;
      const std::size_t offset = ip - ref - 1;
      const std::size_t L = length - 2;
      if (op + 3 > capacity) return 0;
      if (L < 7) {
        out[op++] = static_cast<std::uint8_t>((L << 5) | (offset >> 8));
      } else {
        out[op++] = static_cast<std::uint8_t>((7 << 5) | (offset >> 8));
        out[op++] = static_cast<std::uint8_t>(L - 7);
      }
      out[op++] = static_cast<std::uint8_t>(offset & 0xFF);
      // Index the match's last positions too, so runs keep finding references.
      for (std::size_t p = ip + length - 2; p + 2 < n && p < ip + length; ++p) {
        table[hash3(in + p)] = static_cast<std::uint32_t>(p + 1);
      }
      ip += length;
      literal_start = ip;
    } else {
      ++ip;
    }
  }
  if (!flush_literals(n)) return 0;
  return op;
}

}  // namespace perceptcore
