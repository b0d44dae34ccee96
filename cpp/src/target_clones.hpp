// Private to the core: PERCEPTCORE_CLONES compiles a function for x86-64-v4 (AVX-512), v3 (AVX2,
// FMA) and baseline x86-64, and picks one by the CPU's features when the library loads (GCC
// target_clones), so the extension uses the vector units of the machine it runs on and stays
// portable. Elsewhere it does nothing.
#pragma once

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define PERCEPTCORE_CLONES \
  __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define PERCEPTCORE_CLONES
#endif
