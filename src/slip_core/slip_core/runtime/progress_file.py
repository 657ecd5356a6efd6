"""The completed-step count a node keeps in a file for its launcher's progress bar, written off the node's thread.

Rewriting a small file on ext4 (open with truncation, write, close) took 0.8 ms at p50 and 8.9 ms at worst on
the bench's VM, beside a process writing a bag; once, in a 3D deadbeat run, the simulator's step callback sat
312 ms in it after publishing its outcome, and the next apex went out 92 ms late (a deadline missed, with the
freeze probe quiet). A truncation waits for the filesystem's journal, and that wait has no bound. So the node
only hands the number over (``set``: a lock and a notify, no system call) and a daemon thread writes it, into
a temporary file renamed over the old one: the reader sees one whole number or the one before, never a torn one.
"""

from __future__ import annotations

import threading

from ..artifacts.files import atomic_write


class ProgressFile:
    """Keeps the latest completed-step count in ``path``; ``set`` never touches the filesystem."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._pending: int | None = None
        self._closed = False
        self._error: str | None = None
        self._cv = threading.Condition()
        self._thread = threading.Thread(target=self._run, name=f"progress-file {path}", daemon=True)
        self._thread.start()

    def set(self, steps: int) -> None:
        """Hand over the count to write (the latest wins when the writer falls behind)."""
        with self._cv:
            self._pending = int(steps)
            self._cv.notify()

    @property
    def error(self) -> str | None:
        """Return the first write error as one line (None while every write succeeded)."""
        return self._error

    def close(self, timeout: float = 2.0) -> None:
        """Write what is pending, then stop the writer (waits at most ``timeout`` s)."""
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._closed:
                    self._cv.wait()
                steps, self._pending, closed = self._pending, None, self._closed
            if steps is not None:
                self._write(steps)
            if closed:
                return

    def _write(self, steps: int) -> None:
        try:
            with atomic_write(self.path, "w") as fh:
                fh.write(str(steps))
        except OSError as exc:  # a progress bar is not worth a node: keep the first error, the node logs it
            if self._error is None:
                self._error = f"progress file {self.path}: {exc}"


def read_progress(path: str) -> int:
    """Return the completed-step count in ``path`` (0 when the file is missing or not a number yet)."""
    try:
        with open(path, encoding="ascii") as fh:
            return int(fh.read().strip() or 0)
    except (OSError, ValueError):
        return 0
