#!/usr/bin/env bash
# CI's stand-in for `docker build` (no Docker engine there): lint the Dockerfile with hadolint
# (from PyPI), parse the compose file, and run the image's install steps into a fresh prefix.
set -euo pipefail
cd "$(dirname "$0")/.."
hadolint docker/Dockerfile
python3 -c 'import sys, yaml; doc = yaml.safe_load(open("docker/compose.yaml")); \
    assert "hilctl" in doc["services"], "compose.yaml: no hilctl service"; \
    assert doc["services"]["hilctl"].get("init") is True, "compose.yaml: init: true (PID 1 reaps)"'
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
prefix=$work/hilctl
sh docker/install.sh "$prefix"
"$prefix/bin/hilctl" serve --help > /dev/null
"$prefix/bin/python" -c 'from hilctl.api.app import WEB_DIR; \
    assert (WEB_DIR / "vendor" / "uPlot.iife.min.js").is_file(), "web assets not installed"'
echo "docker/check.sh: Dockerfile lint clean, compose parses, install steps ok"
