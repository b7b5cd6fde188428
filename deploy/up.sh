#!/usr/bin/env bash
# The README's campaign command: installs what a campaign needs on a fresh machine (deploy/setup.sh), builds, and
# runs `coordinator up` with the given arguments (default: the smoke campaign, every stage and variant, ending with
# its report in reports/smoke/).
set -euo pipefail
cd "$(dirname "$0")/.."
source deploy/setup.sh
if [ $# -eq 0 ]; then
  set -- deploy/campaigns/smoke.toml
fi
exec ./target/release/coordinator up "$@"
