"""Progress of a build: bars on a terminal, plain log lines otherwise (docs/scale.md).

:class:`BuildProgress` is told each frame's stage ends (``event``) and each
frame's end (``frame_done``), from this process or from Dask workers through
the scheduler. On a terminal it draws one tqdm bar for the frames, one per
stage (frames past it) and one for the alignment starts; elsewhere (a log
file, CI) it writes one log line per event instead, so nothing but text lands
in the log.
"""

from __future__ import annotations

import logging
import sys
import threading

from . import optioncheck

log = logging.getLogger(__name__)

#: The event the alignment sends after each of its starts.
START_EVENT = "alignment start"

MODES = ("auto", "bars", "log", "off")


class BuildProgress:
    """Bars (or log lines) for the frames of a build.

    Parameters
    ----------
    n_frames : int
        Frames in the build.
    n_starts : int
        Alignment starts per frame (0: no automatic alignment).
    mode : {"auto", "bars", "log", "off"}
        "auto": bars when ``stream`` is a terminal, log lines otherwise.
    stream : file, optional
        Where the bars go (default ``sys.stderr``).
    """

    def __init__(self, n_frames: int, n_starts: int = 0, mode: str = "auto", stream=None):
        optioncheck.choice("mode", mode, MODES)
        self.stream = sys.stderr if stream is None else stream
        if mode == "auto":
            mode = "bars" if _is_terminal(self.stream) else "log"
        self.mode = mode
        self.n_frames, self.n_starts = int(n_frames), int(n_starts)
        self._lock = threading.Lock()  # events from Dask arrive on the client's event-loop thread
        self._bars = {}
        self._starts = {}  # starts seen per frame
        self._done = 0
        if self.mode == "bars":
            self._bar("frames", self.n_frames)
            if self.n_starts:
                self._bar(START_EVENT + "s", self.n_frames * self.n_starts)

    def _bar(self, name, total):
        from tqdm import tqdm

        bar = tqdm(total=total, desc=f"{name:>24}", position=len(self._bars), file=self.stream, leave=True,
                   unit="frame" if name != START_EVENT + "s" else "start", dynamic_ncols=True)
        self._bars[name] = bar
        return bar

    def event(self, label: str, stage: str, **info) -> None:
        """A stage of frame ``label`` has ended (``info``: what it reports, e.g. a start's cost)."""
        with self._lock:
            if self.mode == "log":
                detail = ", ".join(f"{k} {_short(v)}" for k, v in info.items())
                log.info("%s: %s%s", label, stage, f" ({detail})" if detail else "")
            elif self.mode == "bars":
                if stage == START_EVENT:
                    if START_EVENT + "s" in self._bars:
                        self._starts[label] = self._starts.get(label, 0) + 1
                        self._bars[START_EVENT + "s"].update(1)
                    return
                bar = self._bars.get(stage) or self._bar(stage, self.n_frames)
                bar.update(1)

    def frame_done(self, label: str) -> None:
        """Frame ``label`` has ended (built or failed)."""
        with self._lock:
            self._done += 1
            if self.mode == "log":
                log.info("%s: done (%d/%d frames)", label, self._done, self.n_frames)
            elif self.mode == "bars":
                self._bars["frames"].update(1)
                if START_EVENT + "s" in self._bars:  # starts read back from the stage cache send no events
                    self._bars[START_EVENT + "s"].update(max(0, self.n_starts - self._starts.get(label, 0)))

    def close(self) -> None:
        with self._lock:
            for bar in self._bars.values():
                bar.close()
            self._bars = {}


def _short(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _is_terminal(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
