"""SIGINT and SIGTERM during training: the first asks the run to stop after the current chunk
(its checkpoint written), a second stops it at once."""

from __future__ import annotations

import signal
import sys
import threading
from typing import Any

from tqdm import tqdm


def say(text: str) -> None:
    """A line on stderr that leaves a progress bar intact."""
    tqdm.write(text, file=sys.stderr)


class Interrupts:
    """While active, SIGINT and SIGTERM ask the run to stop after the current chunk (recorded
    in ``signal``); a second one stops it at once (KeyboardInterrupt). Outside the main thread
    (where handlers cannot be installed) it records nothing."""

    def __init__(self):
        self.signal: int | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signal is not None:
            raise KeyboardInterrupt
        self.signal = signum
        say(
            f"lvmarl: {signal.Signals(signum).name}: finishing the current chunk, then writing "
            "a checkpoint (send it again to stop at once)"
        )

    def __enter__(self) -> Interrupts:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
