"""Ctrl-C at step boundaries: long jobs checkpoint on an interrupt, and a checkpoint taken in the
middle of a step (parameters half-updated, a random draw already made) would not resume to the
uninterrupted result."""
from __future__ import annotations

import signal
import threading


class ForcedInterrupt(KeyboardInterrupt):
    """A second Ctrl-C while one is held: raised at once, inside a step, so the state is
    inconsistent and must not be checkpointed."""


class StepBoundaries:
    """Within ``with StepBoundaries() as check:``, a SIGINT (Ctrl-C) is held until the loop
    calls ``check()`` between two steps, which raises KeyboardInterrupt there. A second Ctrl-C
    while one is held raises :class:`ForcedInterrupt` at once (the user insists; callers do
    not checkpoint it); one still held when the block ends raises on leaving it. Outside the
    main thread (where Python gets no signals), or where SIGINT is ignored, it is a no-op."""

    def __init__(self):
        self.pending = False
        self._installed = False
        self._old = None

    def _handler(self, signum, frame):
        if self.pending:
            raise ForcedInterrupt
        self.pending = True

    def check(self) -> None:
        """Raise KeyboardInterrupt if a Ctrl-C arrived since the last check."""
        if self.pending:
            self.pending = False
            raise KeyboardInterrupt

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            old = signal.getsignal(signal.SIGINT)
            if old is not signal.SIG_IGN:
                self._old = signal.signal(signal.SIGINT, self._handler)
                self._installed = True
        return self.check

    def __exit__(self, exc_type, exc, tb):
        if self._installed:
            # None: the old handler was not installed from Python; the default is the closest
            signal.signal(signal.SIGINT, signal.default_int_handler if self._old is None else self._old)
            self._installed = False
        if exc_type is None and self.pending:
            self.pending = False
            raise KeyboardInterrupt
        return False
