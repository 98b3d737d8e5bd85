"""Reading a recording in a background thread while the first iterations run.

``BackgroundGroups`` pulls iteration groups of frames from an iterator in a daemon thread, one group ahead
of the consumer at most ``lookahead`` groups (so memory stays bounded), and hands group i to the
consumer as soon as it is read: the first iteration starts after its own frames are decoded, not after the
whole bag. An error in the reader is raised in the consumer at the group it affects.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable



class BackgroundGroups:
    """Groups of frames read in a daemon thread; ``get(i)`` blocks until group i is read (None past the end)."""

    def __init__(self, groups: Iterable[list], lookahead: int = 4):
        self._source = iter(groups)
        self._groups: list[list] = []
        self._done = False
        self._error: BaseException | None = None
        self._wanted = 0
        self._lookahead = max(1, int(lookahead))
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="replay-reader", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for group in self._source:
                if not group:
                    continue
                with self._cond:
                    while len(self._groups) > self._wanted + self._lookahead:
                        self._cond.wait()
                    self._groups.append(group)
                    self._cond.notify_all()
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            with self._cond:
                self._error = exc
        finally:
            with self._cond:
                self._done = True
                self._cond.notify_all()

    def get(self, index: int) -> list | None:
        """Group `index` (waiting for the reader), or None when the recording has fewer groups."""
        with self._cond:
            self._wanted = max(self._wanted, index)
            self._cond.notify_all()
            while index >= len(self._groups) and not self._done:
                self._cond.wait()
            if index < len(self._groups):
                return self._groups[index]
            if self._error is not None:
                raise self._error
            return None

    def __getitem__(self, index: int) -> list:
        group = self.get(index)
        if group is None:
            raise IndexError(index)
        return group

    @property
    def done(self) -> bool:
        """Whether the reader has finished."""
        return self._done

    def all(self) -> list[list]:
        """Every group (waits for the reader)."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        return list(self._groups)
