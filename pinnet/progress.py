"""Progress bars on stderr: smooth in a terminal, sparse in a log file (where a bar redrawn
ten times a second is only noise)."""

from __future__ import annotations

import sys


def progress_bar(total: int, desc: str, unit: str, initial: int = 0):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True,
                mininterval=0.2 if sys.stderr.isatty() else 10.0)
