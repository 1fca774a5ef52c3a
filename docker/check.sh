#!/usr/bin/env bash
# CI's stand-in for `docker build` (no Docker engine there): lint the Dockerfile with hadolint
# (from PyPI), parse the compose file, and run the image's install steps into a fresh prefix.
set -euo pipefail
cd "$(dirname "$0")/.."
hadolint docker/Dockerfile
python3 - <<'PY'
import re, yaml
service = yaml.safe_load(open("docker/compose.yaml"))["services"]["hilctl"]
assert service.get("init") is True, "compose.yaml: init: true (PID 1 reaps)"
assert service.get("ulimits") == {"rtprio": 99, "memlock": -1}, \
    "compose.yaml: ulimits rtprio 99 and memlock -1 (SCHED_FIFO and mlockall for uid 10001)"
assert "cap_add" not in service, "compose.yaml: cap_add gives a non-root user nothing"
let_in = {line[1:].rstrip("/") for line in open(".dockerignore").read().splitlines()
          if line.startswith("!")}
copied = {src.rstrip("/") for line in open("docker/Dockerfile").read().splitlines()
          if (m := re.match(r"COPY (?!--from)(.+) \S+$", line)) for src in m.group(1).split()}
assert copied <= let_in, f".dockerignore leaves out what the Dockerfile copies: {copied - let_in}"
PY
python3 docker/healthcheck.py --target > /dev/null
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
prefix=$work/hilctl
sh docker/install.sh "$prefix"
"$prefix/bin/hilctl" serve --help > /dev/null
"$prefix/bin/python" -c 'from hilctl.api.app import WEB_DIR; \
    assert (WEB_DIR / "vendor" / "uPlot.iife.min.js").is_file(), "web assets not installed"'
echo "docker/check.sh: Dockerfile lint clean, compose parses, install steps ok"
