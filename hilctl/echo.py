"""How a refusal shows the value it refuses: at most :data:`MAX_ECHO_CHARS` characters of it.

A message names the value it refuses, but a value can be a 100 KiB label, a YAML alias repeated a
thousand times or a 300-character path: echoed whole, one bad input makes a refusal of megabytes
(a 92 MB 422, 102 MB on stderr). Every message that shows a value the user gave goes through
:func:`echo` (or :func:`cut` for text already shown as it is): the CLI's, the protocols', the
rig files' and the API's. It imports nothing of ours, so every package may use it.
"""

from __future__ import annotations

from typing import Any

#: The most characters of a value a message shows; the rest is counted, not shown.
MAX_ECHO_CHARS = 200


def cut(text: str, limit: int = MAX_ECHO_CHARS) -> str:
    """``text``, or its first ``limit`` characters and how long it was."""
    if len(text) <= limit:
        return text
    return f"{text[:limit]}… ({len(text)} characters)"


def echo(value: Any) -> str:
    """``repr(value)``, cut to :data:`MAX_ECHO_CHARS` characters (a long value's repr is built
    from its first part only: a string of megabytes is not copied to be cut)."""
    if isinstance(value, str | bytes) and len(value) > MAX_ECHO_CHARS:
        return f"{repr(value[:MAX_ECHO_CHARS])[:MAX_ECHO_CHARS]}… ({len(value)} characters)"
    return cut(repr(value))
