#!/usr/bin/env bash
# Schema-check the Kubernetes manifests: every document of every deploy/k8s/*.yaml (or of the files given as
# arguments) against the bundled OpenAPI schemas of one Kubernetes version, in strict mode (an unknown or
# misspelled field is an error, not silently dropped as `kubectl apply` would do on an old server).
# Offline once kubernetes-validate (PyPI; it bundles the schemas) is installed; exits non-zero on any error.
#   bash deploy/k8s/validate.sh                      # all of deploy/k8s/*.yaml, Kubernetes 1.30
#   K8S_VERSION=1.33.0 bash deploy/k8s/validate.sh   # another bundled version (see `kubernetes-validate --help`)
#   bash deploy/k8s/validate.sh some/other.yaml
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
version="${K8S_VERSION:-1.30.0}"

if ! command -v kubernetes-validate >/dev/null 2>&1; then
  echo "kubernetes-validate not found: pip install kubernetes-validate" >&2
  python3 -m pip install --quiet kubernetes-validate
fi

if [ "$#" -gt 0 ]; then files=("$@"); else files=("$here"/*.yaml); fi
[ -e "${files[0]}" ] || { echo "no manifests found" >&2; exit 2; }

echo "validating ${files[*]} against Kubernetes $version (strict)"
status=0
for f in "${files[@]}"; do
  # --strict: additionalProperties=false everywhere. The tool exits non-zero on a failed document, bad YAML or
  # a version it does not bundle (FATAL), but only warns (exit 0) on a kind it has no schema for: count that too.
  out="$(kubernetes-validate --kubernetes-version "$version" --strict "$f" 2>&1)" || status=1
  printf '%s\n' "$out"
  if grep -qE '^(ERROR|WARN|FATAL)' <<<"$out"; then status=1; fi
  # And every non-empty document in the file must have been reported as passed.
  docs="$(python3 -c 'import sys,yaml; print(sum(1 for d in yaml.safe_load_all(open(sys.argv[1])) if d))' "$f" 2>/dev/null)" || docs="?"
  passed="$(grep -c ' passed for resource ' <<<"$out" || true)"
  if [ "$passed" != "$docs" ]; then
    echo "$f: $passed of $docs documents passed" >&2
    status=1
  fi
done
if [ "$status" -eq 0 ]; then echo "OK: all manifests valid for Kubernetes $version (strict)"; else echo "FAILED" >&2; fi
exit "$status"
