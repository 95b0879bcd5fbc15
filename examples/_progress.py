"""Progress of long work in the examples: what is done, the time so far and an estimate of the time left.

A tqdm bar when tqdm is installed and stderr is a terminal; otherwise (no tqdm, or output to a log or a pipe) one
plain line per step on stdout, which a log keeps readable.
"""

from __future__ import annotations

import sys
import time


def _tqdm():
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm


def seconds(s: float) -> str:
    """A duration for people: 4.2 s, 3 min 05 s, 1 h 02 min."""
    if s < 60:
        return f"{s:.1f} s"
    if s < 3600:
        return f"{int(s // 60)} min {int(s % 60):02d} s"
    return f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min"


class Progress:
    """Steps of `total` units (chunks, variants, frames): step(done, what) after each (plain lines: every one, or
    about `lines` of them, evenly spaced, and the last). The estimate of the time left is the time
    per unit so far times the units left: counted from `start` (default: when the Progress is made), or, with
    after_first=True, from the first step on (when work before the first step is not per unit: infer_vggt runs its whole
    aggregator before the first chunk's heads)."""

    def __init__(
        self,
        total: int,
        unit: str,
        start: float | None = None,
        after_first: bool = False,
        bar: bool | None = None,
        lines: int | None = None,
    ):
        self.total, self.unit, self.after_first = total, unit, after_first
        self.every = 1 if lines is None else max(1, -(-total // lines))  # plain lines: at most about `lines` of them
        self.start = time.perf_counter() if start is None else start
        tqdm = _tqdm()
        if bar is None:
            bar = tqdm is not None and sys.stderr.isatty()
        self.bar = tqdm(total=total, unit=f" {unit}", file=sys.stderr) if bar and tqdm is not None else None
        self.done, self.first = 0, None  # (the first step: its units and time)

    def line(self, done: int, now: float | None = None) -> str:
        """'3 of 10 chunks, 12.0 s so far, about 28.0 s left' (no estimate before it can be made, nor after the
        last)."""
        now = time.perf_counter() if now is None else now
        units = self.unit if self.total == 1 else f"{self.unit}s"
        text = f"{done} of {self.total} {units}, {seconds(now - self.start)} so far"
        since_units, since_time = 0, self.start
        if self.after_first:
            since_units, since_time = self.first if self.first is not None else (done, now)
        if done > since_units and done < self.total:
            per_unit = (now - since_time) / (done - since_units)
            text += f", about {seconds(per_unit * (self.total - done))} left"
        return text

    def step(self, done: int, what: str = "", now: float | None = None) -> None:
        """`done` units of the total are done; `what` says what the last one was (`now`: perf_counter's time)."""
        now = time.perf_counter() if now is None else now
        if self.bar is not None:
            self.bar.update(done - self.done)
            if what:
                self.bar.set_postfix_str(what)
        elif done % self.every == 0 or done == self.total:
            print(f"  {what} ({self.line(done, now)})" if what else f"  {self.line(done, now)}", flush=True)
        if self.first is None:
            self.first = (done, now)
        self.done = done

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
