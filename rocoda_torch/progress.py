"""Progress bars for long steps: tqdm on stderr, or nothing when quiet."""

from __future__ import annotations

import sys


class Progress:
    def __init__(self, desc: str, enabled: bool = True, total: int | None = None) -> None:
        self._bar = None
        if enabled:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, file=sys.stderr, leave=False)

    def update(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
