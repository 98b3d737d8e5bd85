"""Stopping a run cleanly on SIGTERM or Ctrl-C, and the progress bar (views or seconds of recording, ETA, stage).

Stopping: while a run is in progress (``stop_on_signals``), SIGTERM (what deployments, CI runners and
schedulers send) and the first Ctrl-C set a flag instead of killing the process; the run checks it at every
stage boundary (``StopSignal.check``), waits for the stages still running, and raises ``RunStopped``. Every
stage finished so far is in the store with its done marker, so ``scanfleet run --resume RUN_ID`` continues
from there. A second Ctrl-C stops at once (KeyboardInterrupt), which is also resumable: a stage without its
done marker is recomputed. Handlers can only be installed from the main thread; elsewhere (a run inside a
worker thread) the process's own handling applies.

Progress: one bar per run whose total is the view budget (autonomous), the scripted capture's views, or the
recording's duration in seconds (a replay), with tqdm's ETA and the iteration and stage that is running.
"""

from __future__ import annotations

import logging
import signal
import threading
from contextlib import contextmanager
from typing import Iterator

from tqdm.auto import tqdm

from scanfleet.errors import ScanfleetError

log = logging.getLogger(__name__)


class RunStopped(ScanfleetError):
    """The run was asked to stop (SIGTERM or Ctrl-C) and stopped at a stage boundary; it can be resumed."""

    def __init__(self, message: str = "", hint: str = "", signal_number: int = signal.SIGTERM):
        super().__init__(message, hint)
        self.signal_number = int(signal_number)

    @property
    def exit_code(self) -> int:
        """128 + the signal number, as a shell reports a process stopped by that signal."""
        return 128 + self.signal_number


class StopSignal:
    """A stop request set by a signal handler and checked by the run at stage boundaries."""

    def __init__(self) -> None:
        self._signal: int | None = None

    @property
    def requested(self) -> bool:
        """Whether a stop was asked for."""
        return self._signal is not None

    def request(self, signum: int) -> None:
        """Ask the run to stop at the next stage boundary (a second Ctrl-C stops at once)."""
        if self._signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self._signal = int(signum)
        name = signal.Signals(signum).name
        log.warning("%s received: stopping after the running stage (the run can be resumed)%s", name,
                    "; Ctrl-C again to stop at once" if signum == signal.SIGINT else "")

    def clear(self) -> None:
        self._signal = None

    def check(self, run_id: str, where: str, settle=None) -> None:
        """Raise RunStopped if a stop was asked for; settle() first waits for the stages still running."""
        if self._signal is None:
            return
        if settle is not None:
            settle()
        raise RunStopped(f"run {run_id} stopped by {signal.Signals(self._signal).name} {where}; every stage before it "
                         "is stored", hint=f"continue it with `scanfleet run --resume {run_id}` (the same --out)",
                         signal_number=self._signal)


STOP = StopSignal()


@contextmanager
def stop_on_signals(signals: tuple[int, ...] = (signal.SIGTERM, signal.SIGINT)) -> Iterator[StopSignal]:
    """While the block runs, the signals request a stop at the next stage boundary (main thread only)."""
    STOP.clear()
    if threading.current_thread() is not threading.main_thread():
        yield STOP
        return
    previous = {}
    for s in signals:
        try:
            previous[s] = signal.signal(s, lambda signum, frame: STOP.request(signum))
        except (ValueError, OSError):  # not allowed here (an embedding interpreter): keep the default
            continue
    try:
        yield STOP
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        STOP.clear()


class RunProgress:
    """The run's progress bar: done out of total (views, or seconds of recording), ETA, and the running stage."""

    def __init__(self, run_id: str, total: float | None, unit: str, enabled: bool = True):
        self.unit = unit
        if total is not None and unit != "s":
            total = int(total)
        fmt = "{desc}: {percentage:3.0f}%|{bar}| " + ("{n:.0f}/{total:.0f} s of recording" if unit == "s" else "{n_fmt}/{total_fmt} " + unit)
        self.bar = tqdm(desc=f"run {run_id}", total=total, unit=unit, disable=not enabled, dynamic_ncols=True,
                        bar_format=fmt + " [{elapsed}<{remaining}]{postfix}" if total else None)
        self._lock = threading.Lock()
        self.total = total
        self.done = 0.0
        self.current = ""

    def stage(self, iteration: int, name: str) -> None:
        """Show the stage that is running."""
        with self._lock:
            self.current = f"iteration {iteration}: {name}"
            self.bar.set_postfix_str(self.current, refresh=True)

    def advance_to(self, done: float) -> None:
        """Set the amount done (views, or seconds of recording)."""
        with self._lock:
            self.bar.update(max(0.0, done - self.done))
            self.done = max(self.done, float(done))

    def close(self) -> None:
        self.bar.close()
