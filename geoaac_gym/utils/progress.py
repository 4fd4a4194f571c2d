"""The progress display of long jobs, and the words they print about what they did.

One class for every job (collect, sweep, calibration, train): a total, an optional number
already done (a resumed run starts its bar there and says so), a postfix, and messages
printed above the bar. A :class:`Progress` also keeps the :class:`JobCount` of its job, the
counts the command line reports when the job ends or is interrupted
(:func:`current_job`); :func:`plural` is the one place that writes "1 episode", "2 episodes".

>>> with Progress(10, "demo", enabled=False) as bar:
...     bar.update(3)
...     bar.n
3
>>> job = JobCount(480, done=200)
>>> job.resume_line()
'resuming: 200/480 episodes already done'
>>> job.update(280)
>>> job.finish_line(125.2, "runs/compare")
'ran 280 episodes in 125 s (480/480 done) -> runs/compare'
>>> JobCount(5, done=4).update(1) or plural(1, "episode")
'1 episode'
"""

from __future__ import annotations

import sys
from typing import Any

__all__ = ["JobCount", "Progress", "current_job", "plural", "track"]

#: The word of a :class:`Progress` unit in messages.
NOUNS = {"ep": "episode", "obs": "observation", "step": "step", "it": "item"}


def plural(n: int, word: str) -> str:
    """``"1 episode"``, ``"0 episodes"``, ``"2 episodes"``."""
    return f"{n} {word}" + ("" if n == 1 else "s")


class JobCount:
    """How far a job of ``total`` items is: ``done`` finished before this run (``None``:
    not known yet), ``ran`` in this run; the words a command prints about it."""

    def __init__(self, total: int, done: int | None = 0, noun: str = "episode") -> None:
        self.total, self.done, self.ran, self.noun = int(total), done, 0, noun

    def update(self, n: int = 1) -> None:
        self.ran += n

    @property
    def finished(self) -> int:
        """Items done in all, this run's included."""
        return (self.done or 0) + self.ran

    def resume_line(self) -> str | None:
        """What a (re)started job says first: ``None`` for a fresh one, else ``"resuming:
        200/480 episodes already done"`` or ``"nothing to do: all 480 episodes already done"``."""
        if not self.done:
            return None
        if self.done >= self.total:
            return f"nothing to do: all {plural(self.total, self.noun)} already done"
        return f"resuming: {self.done}/{plural(self.total, self.noun)} already done"

    def finish_line(self, seconds: float, dest: Any = None) -> str:
        """``"ran 280 episodes in 125 s (480/480 done) -> DEST"``."""
        line = f"ran {plural(self.ran, self.noun)} in {seconds:.0f} s ({self.finished}/{self.total} done)"
        return line if dest is None else f"{line} -> {dest}"

    def interrupt_line(self) -> str:
        """``"interrupted after 80 episodes (280/480 done)"``."""
        if self.done is None:
            return f"interrupted before any {self.noun} ran"
        return (
            f"interrupted after {plural(self.ran, self.noun)} ({self.finished}/{self.total} done)"
        )


_CURRENT: list[JobCount | None] = [None]


def track(job: JobCount | None) -> JobCount | None:
    """Make ``job`` the current job (what an interrupt reports); returns it."""
    _CURRENT[0] = job
    return job


def current_job() -> JobCount | None:
    """The job a :class:`Progress` (or :func:`track`) registered last; ``None`` if none."""
    return _CURRENT[0]


class Progress:
    """A bar over ``total`` items; ``done`` of them already finished before this run.

    It registers its :class:`JobCount` (``.job``) as the :func:`current_job`."""

    def __init__(
        self, total: int, desc: str, *, done: int = 0, unit: str = "ep", enabled: bool = True
    ) -> None:
        self.total, self.desc, self.n = int(total), desc, int(done)
        self.job = JobCount(total, int(done), NOUNS.get(unit, unit))
        track(self.job)
        self.bar: Any = None
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=done, desc=desc, unit=unit, file=sys.stderr)

    def update(self, n: int = 1) -> None:
        self.n += n
        self.job.update(n)
        if self.bar is not None:
            self.bar.update(n)

    def resume(self, done: int) -> None:
        """``done`` more items were finished before this run (known once the job has looked):
        the bar moves on, the job counts them as done, not as run now."""
        self.n += done
        self.job.done = (self.job.done or 0) + done
        if self.bar is not None:
            self.bar.n = self.bar.initial = self.bar.n + done  # no rate for them
            self.bar.refresh()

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
