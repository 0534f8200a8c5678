#!/bin/sh
# System libraries the benchmark's reference renderer needs (Mitsuba 3 / drjit, CPU).
#
# drjit JIT-compiles through the system's libLLVM. On Debian 12 the default is LLVM 15,
# whose backend aborts the first path-tracing kernel ("LLVM ERROR: Cannot select ...
# fmaximum"). LLVM >= 16 works; bench/reference.py points DRJIT_LIBLLVM_PATH at the newest
# libLLVM it finds. This script installs libllvm19 (Debian 12 has it in bookworm main) when
# no libLLVM >= 16 is present: as root directly, otherwise it prints the command to run.
set -eu

have_new_llvm() {
  for f in /usr/lib/llvm-*/lib/libLLVM*.so* /usr/lib/*-linux-gnu/libLLVM*.so* /usr/lib64/libLLVM*.so*; do
    [ -e "$f" ] || continue
    v=$(basename "$f" | sed -n 's/^libLLVM[-.]\{0,1\}\(so\.\)\{0,1\}\([0-9][0-9]*\).*/\2/p')
    [ -n "$v" ] || v=$(echo "$f" | sed -n 's/.*llvm-\([0-9][0-9]*\).*/\1/p')
    [ -n "$v" ] && [ "$v" -ge 16 ] && return 0
  done
  return 1
}

if have_new_llvm; then
  exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
  echo "installing libllvm19 (drjit needs LLVM >= 16)"
  apt-get update -qq
  if ! DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null; then
    # older or newer releases: take the newest libllvmNN (NN >= 16) the archive offers
    pkg=$(apt-cache search --names-only '^libllvm[0-9]+$' | cut -d' ' -f1 | sed 's/libllvm//' \
          | awk '$1 >= 16' | sort -n | tail -1)
    [ -n "$pkg" ] || { echo "no libllvm >= 16 in the apt archive"; exit 1; }
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "libllvm$pkg" >/dev/null
  fi
else
  echo "drjit needs libLLVM >= 16: run 'sudo apt-get install libllvm19' (or set DRJIT_LIBLLVM_PATH)"
  exit 1
fi
