#!/bin/sh
# The image's install steps, in one place: the Dockerfile's build stage runs this, and CI runs it
# too (docker/check.sh), because no Docker engine is available there. Run from the source tree.
set -eu
prefix=${1:?usage: docker/install.sh PREFIX}
python3 -m venv "$prefix"
"$prefix/bin/pip" install --no-cache-dir --upgrade "pip>=24"
"$prefix/bin/pip" install --no-cache-dir ".[fast]"
"$prefix/bin/hilctl" --version
