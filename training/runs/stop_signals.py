"""SIGINT and SIGTERM during training (``training.train_ppo``): the first one stops training
cleanly (the run is saved and marked interrupted), one during a save is held until the files
are complete. The exit status is 128 + the signal number, what shells report."""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Any

# Signals that stop training cleanly (the run saved, marked interrupted); the exit status is
# 128 + the signal number, what shells report: 130 for a Ctrl-C, 143 for SIGTERM.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
EXIT_INTERRUPTED = 128 + signal.SIGINT
EXIT_TERMINATED = 128 + signal.SIGTERM


class Stopped(KeyboardInterrupt):
    """Training was stopped by ``signum`` (SIGINT or SIGTERM). A ``KeyboardInterrupt``, so
    that what handles a Ctrl-C handles a SIGTERM the same way. Raised out of
    :func:`training.train_ppo.train` only before the run folder is written."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


class StopSignals:
    """SIGINT and SIGTERM during :func:`training.train_ppo.train`: while ``raising``, the
    first one raises :class:`Stopped` (training ends, the run is saved); otherwise, or inside
    :meth:`held`, it is recorded in ``caught`` and acted on afterwards. Only the default
    handlers are replaced (Python's Ctrl-C handler, SIGTERM's default action); an ignored
    signal stays ignored, and off the main thread nothing changes (signals go to the main
    thread)."""

    def __init__(self, replace_any: bool = False):
        self.raising = False
        self.caught: list[int] = []
        self._previous: dict[int, Any] = {}
        # True: replace any Python-level handler but SIG_IGN (ray.init installs a SIGTERM
        # handler that ends the driver at once; training.train_rllib takes it over)
        self.replace_any = replace_any

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is not threading.main_thread():
            return self
        defaults = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL}
        for signum in STOP_SIGNALS:
            current = signal.getsignal(signum)
            if current is defaults[signum] or (self.replace_any and current is not signal.SIG_IGN):
                self._previous[signum] = signal.signal(signum, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def _handler(self, signum, _frame) -> None:
        self.caught.append(int(signum))
        if self.raising:
            self.raising = False  # one raise: a second signal does not cut the handling short
            raise Stopped(signum)

    def first(self) -> int | None:
        return self.caught[0] if self.caught else None

    @contextlib.contextmanager
    def held(self):
        """Hold a signal until the files being written are complete, then raise it if it
        would have been raised without the hold."""
        was, self.raising = self.raising, False
        n = len(self.caught)
        try:
            yield
        finally:
            self.raising = was
        if was and len(self.caught) > n:
            self.raising = False
            raise Stopped(self.caught[n])
