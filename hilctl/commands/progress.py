"""The progress bar of the long commands (protocol runs, replay): tqdm on stderr, shown only
when stderr is a terminal (``disable=None``), so piped output and ``--json`` stay clean."""

from __future__ import annotations

import sys
from typing import Any

from tqdm import tqdm


def terminal_bar(**kwargs: Any) -> tqdm:
    return tqdm(file=sys.stderr, disable=None, dynamic_ncols=True, **kwargs)
