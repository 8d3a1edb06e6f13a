#!/usr/bin/env bash
# The learning tests on both instruction sets the kernels dispatch to: the default build
# (AVX-512 GEMM microkernels and SIMD loops where the CPU has AVX-512F) and the AVX2-only
# build of the same code (`--no-default-features`: the worker's `avx512` feature off). The
# two add in different orders and so follow different training trajectories: on an
# AVX-512 machine this one script proves the tests on both. On an AVX2 CPU both builds
# run the AVX2 path; the script says so.
#
#   scripts/learning-both-isas.sh           # the learning tests `cargo test` runs
#   scripts/learning-both-isas.sh --study   # the seed study behind their bounds (long;
#                                           # GROUNDLAB_LEARNING_SEEDS, _CASES as in
#                                           # worker/tests/learning.rs)
set -euo pipefail
cd "$(dirname "$0")/.."

model=$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ *//')
if grep -qw avx512f /proc/cpuinfo; then
  echo "CPU: $model, with AVX-512F: the two builds run different kernels"
else
  echo "CPU: $model, without AVX-512F: both builds run the AVX2 + FMA kernels (one ISA proven)"
fi

extra=(-- --nocapture)
if [[ "${1:-}" == "--study" ]]; then
  extra=(-- --ignored --nocapture)
fi

echo "== default build (avx512 feature on)"
cargo test -p groundlab-worker --test learning "${extra[@]}"
echo "== AVX2-only build (--no-default-features)"
cargo test -p groundlab-worker --no-default-features --test learning "${extra[@]}"
