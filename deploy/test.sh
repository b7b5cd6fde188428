#!/usr/bin/env bash
# The project's test command: installs what the tests need on a fresh machine, builds every binary once in the
# release profile (the one profile used for tests and benchmarks), and runs the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
command -v cc >/dev/null 2>&1 || need_apt+=(build-essential)
command -v pkg-config >/dev/null 2>&1 || need_apt+=(pkg-config)
# the renderer's tests draw through Mesa's software Vulkan driver (lavapipe) when there is no GPU
ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 || need_apt+=(mesa-vulkan-drivers libvulkan1)
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}"
  else
    echo "missing: ${need_apt[*]} (install them, or run this script as root)" >&2
    exit 1
  fi
fi

export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"
# the end-to-end tests in tests/ run the real `coordinator` and `worker` binaries; `cargo test` only builds the
# binaries of the package under test, so build them first. `--all-targets` resolves features as the test build
# does, so `cargo test` then compiles nothing again (with `--bins` alone a fresh machine built ~150 crates twice).
cargo build --release --workspace --all-targets
cargo test --release --workspace
