"""One rule for when the command-line tools show tracebacks instead of one-line errors."""

from __future__ import annotations

import os
from collections.abc import Sequence

__all__ = ["DEBUG_ENV", "DEBUG_FLAG", "debug_requested"]

#: Command-line flag and environment variable that show the full usage and traceback of
#: an error instead of its one-line message.
DEBUG_FLAG = "--debug"
DEBUG_ENV = "SIR_DEBUG"


def debug_requested(args: Sequence[str] = ()) -> bool:
    """Whether ``--debug`` is among ``args`` or ``SIR_DEBUG`` is set to a true value
    (anything but empty, ``0``, ``false``, ``no`` or ``off``)."""
    env = os.environ.get(DEBUG_ENV, "").strip().lower()
    return DEBUG_FLAG in args or env not in ("", "0", "false", "no", "off")
