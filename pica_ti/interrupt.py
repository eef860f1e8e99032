"""Ctrl-C at step boundaries: long jobs checkpoint on an interrupt, and a checkpoint taken in the
middle of a step (parameters half-updated, a random draw already made) would not resume to the
uninterrupted result."""
from __future__ import annotations

import signal
import threading


class StepBoundaries:
    """Within ``with StepBoundaries() as check:``, a SIGINT (Ctrl-C) is held until the loop
    calls ``check()`` between two steps, which raises KeyboardInterrupt there. A second Ctrl-C
    while one is held raises at once (the user insists); one still held when the block ends
    raises on leaving it. Outside the main thread (where Python gets no signals) it is a
    no-op."""

    def __init__(self):
        self.pending = False
        self._old = None

    def _handler(self, signum, frame):
        if self.pending:
            raise KeyboardInterrupt
        self.pending = True

    def check(self) -> None:
        """Raise KeyboardInterrupt if a Ctrl-C arrived since the last check."""
        if self.pending:
            self.pending = False
            raise KeyboardInterrupt

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self.check

    def __exit__(self, exc_type, exc, tb):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
            self._old = None
        if exc_type is None and self.pending:
            self.pending = False
            raise KeyboardInterrupt
        return False
