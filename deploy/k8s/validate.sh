#!/usr/bin/env bash
# Validates the manifests in deploy/k8s offline, against the Kubernetes API schemas bundled in
# kubernetes-validate (PyPI, pinned below), strictly (unknown fields are errors), for every
# Kubernetes minor version from MIN_K8S to MAX_K8S. Then proves the validator can fail: a copy of
# the Deployment with a misspelt field must be rejected. No cluster and no network at validation
# time; the first run installs kubernetes-validate into a virtual environment ($VENV).
#
#   deploy/k8s/validate.sh            # prints one line per resource and version, exits non-zero on failure
#
# The cross-file rules (grace period vs. drain deadline, probe paths, the autoscaler's metric
# being one the server exports, the container args parsing as `echovla serve`) are checked by
# tests/deploy_manifests.rs, which runs in CI with nothing but the Rust toolchain.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
VENV=${VENV:-$repo/target/k8s-validate-venv}
VALIDATOR_VERSION=1.37.0
MIN_K8S=${MIN_K8S:-30}   # the preStop sleep action (deployment.yaml) is on by default from 1.30
MAX_K8S=${MAX_K8S:-37}

if ! "$VENV/bin/kubernetes-validate" --version 2>/dev/null | grep -q "$VALIDATOR_VERSION"; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet "kubernetes-validate==$VALIDATOR_VERSION"
fi
echo "validator: $("$VENV/bin/kubernetes-validate" --version) (bundled schemas, --strict)"

# Every Kubernetes resource here; kustomization.yaml is kustomize's own file, not an API object.
manifests=()
for f in "$here"/*.yaml; do
    [[ $(basename "$f") == kustomization.yaml ]] && continue
    manifests+=("$f")
done
# kustomization.yaml must list exactly those files.
listed=$(sed -n 's/^  - \(.*\.yaml\)$/\1/p' "$here/kustomization.yaml" | sort)
present=$(for f in "${manifests[@]}"; do basename "$f"; done | sort)
if [[ "$listed" != "$present" ]]; then
    echo "kustomization.yaml lists: $listed" >&2
    echo "deploy/k8s has:           $present" >&2
    exit 1
fi

resources=$(cat "${manifests[@]}" | grep -c '^kind:')
echo "files: $(for f in "${manifests[@]}"; do basename "$f"; done | tr '\n' ' ')($resources resources)"
failed=0
for minor in $(seq "$MIN_K8S" "$MAX_K8S"); do
    if "$VENV/bin/kubernetes-validate" --strict --quiet -k "1.$minor.0" "${manifests[@]}"; then
        echo "Kubernetes 1.$minor: $resources resources valid"
    else
        echo "Kubernetes 1.$minor: INVALID (above)"
        failed=1
    fi
done

# The validator must reject a broken manifest, or the lines above prove nothing.
broken=$(mktemp --suffix=.yaml)
trap 'rm -f "$broken"' EXIT
sed 's/terminationGracePeriodSeconds:/terminationGracePeriodSecond:/' "$here/deployment.yaml" >"$broken"
if "$VENV/bin/kubernetes-validate" --strict --quiet -k "1.$MAX_K8S.0" "$broken" >/dev/null 2>&1; then
    echo "FAIL: a Deployment with a misspelt field passed validation" >&2
    failed=1
else
    echo "ok: a Deployment with a misspelt field is rejected"
fi

if [[ $failed -ne 0 ]]; then
    echo "FAIL: the manifests do not validate" >&2
    exit 1
fi
echo "all manifests valid for Kubernetes 1.$MIN_K8S-1.$MAX_K8S"
