"""The progress a study reports: the live line (``ProgressLine``: bar, episodes, simulated seconds,
wall time, ETA) and its pieces, shared by ``study.run_study`` and the command line."""

from __future__ import annotations

import math
import sys


class ProgressLine:
    """A live progress line on a stream (stderr by default): rewritten in place with ``\\r`` on a
    terminal, one plain line per update otherwise (logs, pipes)."""

    def __init__(self, stream=None):
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._width = 0

    def __call__(self, text: str, *, done: bool = False):
        if self.tty:
            self.stream.write("\r" + text.ljust(self._width) + ("\n" if done else ""))
            self._width = 0 if done else len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


def _bar(fraction: float, width: int = 20) -> str:
    n = int(round(max(0.0, min(1.0, fraction)) * width))
    return "[" + "#" * n + "." * (width - n) + "]"


def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m" if seconds >= 3600 else (
        f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s")


def _batch_label(items) -> str:
    methods = list(dict.fromkeys(m for m, _ in items))
    eps = sorted({i for _, i in items})
    span = f"{eps[0]}" if len(eps) == 1 else f"{eps[0]}-{eps[-1]}"
    return f"{'+'.join(methods)} episodes {span}"


def _eta(chunk_walls: list, left: int) -> float:
    """Seconds for ``left`` more chunks at the mean wall time of the chunks after the first (which compiled)."""
    timed = chunk_walls[1:]
    return sum(timed) / len(timed) * left if timed else (0.0 if left == 0 else float("nan"))
