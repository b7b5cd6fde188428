#!/usr/bin/env bash
# What both README commands need on a fresh Debian machine: a C toolchain, pkg-config, and Mesa's software Vulkan
# driver (lavapipe) for the renderer when there is no GPU. Then one release build of every target: the campaign
# command and the test command build with this same feature set, so switching between them compiles nothing.
# Sourced by deploy/up.sh and deploy/test.sh.
set -euo pipefail
need_apt=()
command -v cc >/dev/null 2>&1 || need_apt+=(build-essential)
command -v pkg-config >/dev/null 2>&1 || need_apt+=(pkg-config)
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
# `--all-targets` resolves features as the test build does (tests' dev-dependencies included), so `cargo test`
# and the campaign command then compile nothing again.
cargo build --release --workspace --all-targets
