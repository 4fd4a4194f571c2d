"""The progress display of long jobs: a tqdm bar on stderr, or nothing when quiet.

One class for every job (collect, sweep, calibration, train): a total, an optional number
already done (a resumed run starts its bar there and says so), a postfix, and messages
printed above the bar.

>>> with Progress(10, "demo", enabled=False) as bar:
...     bar.update(3)
...     bar.n
3
"""

from __future__ import annotations

import sys
from typing import Any

__all__ = ["Progress"]


class Progress:
    """A bar over ``total`` items; ``done`` of them already finished before this run."""

    def __init__(
        self, total: int, desc: str, *, done: int = 0, unit: str = "ep", enabled: bool = True
    ) -> None:
        self.total, self.desc, self.n = int(total), desc, int(done)
        self.bar: Any = None
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=done, desc=desc, unit=unit, file=sys.stderr)

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.bar is not None:
            self.bar.update(n)

    def set_postfix(self, text: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(text, refresh=False)

    def write(self, text: str) -> None:
        """Print ``text`` above the bar (always, even when the bar is disabled)."""
        if self.bar is not None:
            self.bar.write(text, file=sys.stderr)
        else:
            print(text, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
