#!/usr/bin/env bash
# The README's campaign command: installs what a campaign needs on a fresh machine (deploy/setup.sh), builds, and
# runs `coordinator up` with the given arguments (default file: the smoke campaign, every stage and variant, ending with
# its report in reports/smoke/).
set -euo pipefail
cd "$(dirname "$0")/.."
source deploy/setup.sh
# no campaign file named (no arguments, or options alone such as `--data-dir D`): the smoke campaign
has_file=0
for a in "$@"; do
  case "$a" in *.toml) has_file=1 ;; esac
done
if [ $# -eq 0 ] || { [ "$has_file" -eq 0 ] && [ "${1#-}" != "$1" ]; }; then
  set -- deploy/campaigns/smoke.toml "$@"
fi
exec ./target/release/coordinator up "$@"
