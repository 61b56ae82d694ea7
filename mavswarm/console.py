"""Lines for the operator on stderr that a full disk under the log cannot turn into a crash.

A process whose stderr is a file on a full disk gets ``OSError`` (ENOSPC) from ``print``, and Python exits
120 when it cannot flush stderr at the end: a world that flew its run would look crashed and be flown again.
``say`` drops the line instead (the process's own outputs — exit status, recording — tell the rest) and
sends whatever follows to /dev/null.
"""

from __future__ import annotations

import os
import sys


def say(text: str, stream: str = "stderr") -> bool:
    """Print ``text`` on ``stream`` ("stderr" or "stdout"); False (and that stream muted from here on)
    where it cannot be written."""
    try:
        print(text, file=getattr(sys, stream), flush=True)
        return True
    except OSError:
        setattr(sys, stream, open(os.devnull, "w"))
        return False
