"""The errors a protocol's user can act on; the CLI prints them as one message and exits 2.

Defined here, not taken from ``hilctl``: protocols depend only on the model, and the CLI and the
service know these types.
"""

from __future__ import annotations

from collections.abc import Iterable

#: The most problems a refusal lists; the rest are counted. A thousand aliases of one bad value
#: are a thousand problems, and a refusal is for reading (it was 102 MB on stderr).
MAX_LISTED_PROBLEMS = 50


class ProtocolInputError(ValueError):
    """Bad input to a protocol run: its file or a run's options. The message names the field,
    the value and what is allowed."""


class ProtocolError(ProtocolInputError):
    """A protocol file that cannot run; ``errors`` holds one path-qualified line per problem,
    the first :data:`MAX_LISTED_PROBLEMS` of them (``unlisted`` counts the others)."""

    def __init__(self, source: str, errors: Iterable[str]) -> None:
        every = list(dict.fromkeys(errors))  # ordered, without duplicates
        self.errors = every[:MAX_LISTED_PROBLEMS]
        self.unlisted = len(every) - len(self.errors)
        lines = "\n".join(f"  {e}" for e in self.errors)
        more = f"\n  … and {self.unlisted} more" if self.unlisted else ""
        super().__init__(f"{source}: {len(every)} error(s):\n{lines}{more}")
