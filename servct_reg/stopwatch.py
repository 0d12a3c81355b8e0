"""Seconds per stage of a run (what ``timings.json`` reports)."""

from __future__ import annotations

import time


class Stopwatch:
    """Seconds per stage, in the order the stages ran: call it with a stage's name
    when the stage ends; ``seconds`` maps each name to its duration (rounded to ms).

    ``on_lap``, if given, is called as ``on_lap(name, seconds=...)`` at each stage's
    end (the build's progress display)."""

    def __init__(self, on_lap=None):
        self.seconds = {}
        self._on_lap = on_lap
        self._t = time.perf_counter()

    def __call__(self, name):
        now = time.perf_counter()
        self.seconds[name] = round(now - self._t, 3)
        self._t = now
        if self._on_lap is not None:
            self._on_lap(name, seconds=self.seconds[name])
