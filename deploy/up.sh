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
# named pretrained weights (`pretrained = "weights:<name>"`) the campaign uses: fetched, checked and converted into
# the weights directory the local workers read (CACTI_WEIGHTS_DIR, default ~/.cache/cacti/weights)
for a in "$@"; do
  case "$a" in
    *.toml)
      [ -f "$a" ] || continue
      for name in $(grep -o 'weights:[A-Za-z0-9_-]*' "$a" | sort -u | cut -d: -f2); do
        bash deploy/tools/fetch-weights.sh "$name" "${CACTI_WEIGHTS_DIR:-$HOME/.cache/cacti/weights}" >/dev/null
      done
      ;;
  esac
done
exec ./target/release/coordinator up "$@"
