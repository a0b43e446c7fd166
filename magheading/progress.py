"""Progress of long computations: library callbacks, and the line the command line draws.

Library code never prints.  A long function takes ``progress``, a callable
``progress(done, total)`` (:data:`ProgressCallback`) that it calls as the work advances
(``run_campaign``, ``estimate_checkpointed``, ``estimate_robust``, ``run_release_study``).
Loops that sit deep below an API without such a parameter (the RTS smoother under
``calibrate``) call :func:`report`, which forwards to the callback installed for the current
context by :func:`reporting` and does nothing otherwise.

:class:`ProgressLine` is the command line's renderer, on stderr: in a terminal one line
refreshed in place (at most ten times a second); otherwise (redirected to a file or a pipe, a CI
log) one line each time another ``step_percent`` (5 %) is done, so a long run still says how far
it is.  ``quiet=True`` draws nothing.
"""

from __future__ import annotations

import contextvars
import math
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import IO

__all__ = ["ProgressCallback", "ProgressLine", "WorkCounter", "report", "reporting",
           "format_seconds"]

#: ``progress(done, total)``: ``done`` of ``total`` units of work are finished.
ProgressCallback = Callable[[int, int], None]

_current: contextvars.ContextVar[ProgressCallback | None] = contextvars.ContextVar(
    "magheading_progress", default=None)


@contextmanager
def reporting(callback: ProgressCallback | None) -> Iterator[None]:
    """Install ``callback`` for :func:`report` calls made inside the ``with`` block."""
    token = _current.set(callback)
    try:
        yield
    finally:
        _current.reset(token)


def report(done: int, total: int) -> None:
    """Forward ``(done, total)`` to the callback of :func:`reporting` (no-op without one)."""
    cb = _current.get()
    if cb is not None:
        cb(done, total)


class WorkCounter:
    """Units of work of a loop, forwarded to :func:`report` about every 0.5 % of ``total``.

    Costs one comparison per :meth:`add` when no callback is installed.
    """

    def __init__(self, total: int) -> None:
        self.total = max(int(total), 1)
        self.done = 0
        self.active = _current.get() is not None
        self._every = max(1, self.total // 200)
        self._next = 0

    def add(self, n: int = 1) -> None:
        if not self.active:
            return
        self.done += n
        if self.done >= self._next:
            report(min(self.done, self.total), self.total)
            self._next = self.done + self._every

    def finish(self) -> None:
        """Report the whole work as done."""
        if self.active:
            self.done = self.total
            report(self.total, self.total)


def format_seconds(seconds: float) -> str:
    """``42 s``, ``3 min 05 s``, ``1 h 02 min``."""
    if not math.isfinite(seconds):
        return "?"
    s = int(round(max(seconds, 0.0)))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


class ProgressLine:
    """Progress of one command on a stream (default stderr).

    Parameters
    ----------
    label : str
        Prefix of every line (the command, e.g. ``"estimate"``).
    stream : file, optional
        Where to draw (default ``sys.stderr`` at the time of each write).
    quiet : bool
        Draw nothing.
    tty : bool, optional
        Force the terminal (refreshing) or the line-per-step rendering (default: the stream's
        ``isatty()``).
    step_percent : float
        Off a terminal, one line each time this share more is done.
    unit : str
        Name of the units counted (``"rows"``, ``"runs"``).
    clock : callable
        Seconds (monotonic), for tests.

    Use it as the ``progress`` callback of a library function; :meth:`stage` announces a step
    without a count (reading, writing), :meth:`close` ends the refreshing line.
    """

    def __init__(self, label: str, stream: IO[str] | None = None, *, quiet: bool = False,
                 tty: bool | None = None, step_percent: float = 5.0, unit: str = "",
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not step_percent > 0:
            raise ValueError(f"step_percent must be > 0, got {step_percent}")
        self.label = label
        self._stream = stream
        self.quiet = quiet
        self._tty = tty
        self.step = float(step_percent)
        self.unit = unit
        self._clock = clock
        self._t0 = clock()
        self._t_first: float | None = None
        self._done_first = 0
        self._next_pct = 0.0
        self._last_draw = -math.inf
        self._open = False  # a refreshing line is on screen without its newline
        self.what = ""
        self.lines = 0  # lines written (for tests and the summary)

    # ---------------------------------------------------------------- stream
    @property
    def stream(self) -> IO[str]:
        return self._stream if self._stream is not None else sys.stderr

    @property
    def is_tty(self) -> bool:
        if self._tty is not None:
            return self._tty
        try:
            return bool(self.stream.isatty())
        except (AttributeError, ValueError):
            return False

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError):  # a closed pipe must not end the computation
            pass

    def _end_line(self) -> None:
        if self._open:
            self._write("\n")
            self._open = False

    # ---------------------------------------------------------------- API
    def stage(self, text: str) -> None:
        """One line ``label: text`` (a step without a count); starts a new count."""
        if self.quiet:
            return
        self._end_line()
        self._write(f"{self.label}: {text}\n")
        self.lines += 1
        self.what = ""
        self._t_first = None
        self._next_pct = 0.0

    def counting(self, what: str) -> ProgressLine:
        """Name what the following counts are about (``"estimating"``); returns ``self``."""
        self.what = what
        self._t_first = None
        self._next_pct = 0.0
        return self

    def __call__(self, done: int, total: int) -> None:
        if self.quiet or total <= 0:
            return
        now = self._clock()
        if self._t_first is None:
            self._t_first, self._done_first = now, int(done)
        frac = min(max(done / total, 0.0), 1.0)
        pct = 100.0 * frac
        text = self._text(int(done), int(total), pct, now)
        if self.is_tty:
            if done >= total:
                if self._next_pct < math.inf:
                    self._write("\r" + text + "\x1b[K\n")
                    self._open = False
                    self.lines += 1
                    self._next_pct = math.inf
            elif now - self._last_draw >= 0.1:
                self._write("\r" + text + "\x1b[K")
                self._open = True
                self._last_draw = now
            return
        if done >= total:
            if self._next_pct < math.inf:  # the final line once
                self._write(text + "\n")
                self.lines += 1
                self._next_pct = math.inf
        elif pct + 1e-9 >= self._next_pct:
            self._write(text + "\n")
            self.lines += 1
            self._next_pct = (math.floor(pct / self.step + 1e-9) + 1) * self.step

    def _text(self, done: int, total: int, pct: float, now: float) -> str:
        unit = f" {self.unit}" if self.unit else ""
        what = f"{self.what} " if self.what else ""
        elapsed = now - self._t0
        text = f"{self.label}: {what}{pct:5.1f} % ({done}/{total}{unit}), {format_seconds(elapsed)}"
        t_first = self._t_first if self._t_first is not None else now
        rate_done = done - self._done_first
        if 0 < rate_done and done < total and now > t_first:
            left = (total - done) * (now - t_first) / rate_done
            text += f", ~{format_seconds(left)} left"
        return text

    def elapsed(self) -> float:
        """Seconds since the line was made."""
        return self._clock() - self._t0

    def close(self) -> None:
        """End a refreshing line (call before printing anything else to the stream)."""
        self._end_line()

    def __enter__(self) -> ProgressLine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
