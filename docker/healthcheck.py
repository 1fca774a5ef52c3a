"""The image's health check: GET /api/v1/health where the service in this container listens.

The address is the one the running ``hilctl serve`` was given: its ``--host``/``--port`` (read
from its command line in /proc), else ``HILCTL_HOST``/``HILCTL_PORT``, else the service's defaults,
so ``docker run hilctl serve --port 9000`` is checked on 9000 with no variable to keep in step.
Standard library only, and no hilctl import: it runs every 15 s beside the loop.

    python healthcheck.py            exit 0 if healthy, 1 if not (Docker's HEALTHCHECK contract)
    python healthcheck.py --target   print the URL it would ask, and exit
"""

from __future__ import annotations

import argparse
import os
import sys
import urllib.request
from collections.abc import Iterable, Mapping
from pathlib import Path

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
_ANY_ADDRESS = {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}


def serve_argv(cmdlines: Iterable[list[str]]) -> list[str] | None:
    """The arguments after ``hilctl serve`` of the first command line that runs it."""
    for argv in cmdlines:
        for i, arg in enumerate(argv[:-1]):
            if Path(arg).name == "hilctl" and argv[i + 1] == "serve":
                return argv[i + 2:]
    return None


def health_url(argv: list[str], env: Mapping[str, str]) -> str:
    """The URL of the health endpoint of a service started with ``argv`` in ``env``."""
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--host", default=env.get("HILCTL_HOST", DEFAULT_HOST))
    parser.add_argument("--port", default=env.get("HILCTL_PORT", str(DEFAULT_PORT)))
    args, _ = parser.parse_known_args(argv)
    host = _ANY_ADDRESS.get(args.host, args.host)
    if ":" in host:
        host = f"[{host}]"
    return f"http://{host}:{int(args.port)}/api/v1/health"


def _cmdlines() -> Iterable[list[str]]:
    for pid in sorted(int(e.name) for e in Path("/proc").iterdir() if e.name.isdigit()):
        try:
            raw = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:  # it exited, or is not ours to read
            continue
        yield raw.decode(errors="replace").split("\0")[:-1]


def main(args: list[str]) -> int:
    url = health_url(serve_argv(_cmdlines()) or [], os.environ)
    if args == ["--target"]:
        print(url)
        return 0
    try:
        with urllib.request.urlopen(url, timeout=2) as response:
            return 0 if response.status == 200 else 1
    except OSError as exc:
        print(f"healthcheck: {url}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
