#!/usr/bin/env bash
# The project's test command: installs what the tests need on a fresh machine and builds every target once in the
# release profile (deploy/setup.sh: the one profile and feature set used for tests, benchmarks and campaigns), then
# runs the whole test suite. The end-to-end tests in tests/ run the real `coordinator` and `worker` binaries.
set -euo pipefail
cd "$(dirname "$0")/.."
source deploy/setup.sh
cargo test --release --workspace
