"""The errors a protocol's user can act on; the CLI prints them as one message and exits 2.

Defined here, not taken from ``hilctl``: protocols depend only on the model, and the CLI and the
service know these types.
"""

from __future__ import annotations

from collections.abc import Iterable


class ProtocolInputError(ValueError):
    """Bad input to a protocol run: its file or a run's options. The message names the field,
    the value and what is allowed."""


class ProtocolError(ProtocolInputError):
    """A protocol file that cannot run; ``errors`` holds one path-qualified line per problem."""

    def __init__(self, source: str, errors: Iterable[str]) -> None:
        self.errors = list(dict.fromkeys(errors))  # ordered, without duplicates
        lines = "\n".join(f"  {e}" for e in self.errors)
        super().__init__(f"{source}: {len(self.errors)} error(s):\n{lines}")
