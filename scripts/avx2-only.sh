#!/usr/bin/env bash
# Runs a command with AVX-512, VNNI and AMX hidden from it, natively, so that ONNX Runtime and
# the Rust code pick their AVX2 + FMA kernels: how an AVX2 lab PC's instruction set performs on
# this CPU (scripts/avx2-only/avx2_only.c says how; needs CPUID faulting, `cpuid_fault` in
# /proc/cpuinfo). Example: scripts/avx2-only.sh target/release/pptac bench policy
# Builds the shim once into $PPTAC_CACHE/avx2-only (default ~/.cache/pptac).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cache="${PPTAC_CACHE:-$HOME/.cache/pptac}/avx2-only"
source="$here/avx2-only/avx2_only.c"
library="$cache/libavx2only-$(sha256sum "$source" | cut -c1-12).so"
if [ ! -f "$library" ]; then
  mkdir -p "$cache"
  cc -O2 -shared -fPIC -Wall -Wextra -Werror -o "$library.tmp" "$source"
  mv "$library.tmp" "$library"
fi
if [ $# -eq 0 ]; then
  echo "usage: scripts/avx2-only.sh COMMAND [ARGS...]" >&2
  exit 2
fi
LD_PRELOAD="$library${LD_PRELOAD:+:$LD_PRELOAD}" exec "$@"
