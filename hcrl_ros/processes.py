"""What our processes share about signals and children, without rclpy: a child that dies with its parent
(`die_with_parent`, a Popen preexec_fn), and SIGINT / SIGTERM caught as a stop flag (`StopSignals`)."""
from __future__ import annotations

import ctypes
import signal
import threading

_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Popen's preexec_fn (in the child, between fork and exec): the kernel SIGKILLs the child when the thread
    that forked it ends, so no child outlives a killed parent (Linux only; elsewhere nothing happens). Start
    such children from the main thread: a worker thread's end would kill them too."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except Exception:
        pass


class StopSignals:
    """SIGINT and SIGTERM (or `signals`) caught instead of ending the process, so that it stops its own way:
    true once one has come; `signal` is the last one, `count` how many came (a second can mean "hurry");
    `is_set()` and `wait(timeout)` as a threading.Event's, woken by the first signal. With
    `raise_interrupt`, each signal also raises KeyboardInterrupt, as Ctrl-C does.

        with StopSignals() as stop:      # or stop = StopSignals().install() ... stop.restore()
            while not stop:
                ...
    """

    def __init__(self, signals=(signal.SIGINT, signal.SIGTERM), raise_interrupt: bool = False):
        self.signals = tuple(signals)
        self.raise_interrupt = raise_interrupt
        self.received: list[int] = []
        self._event = threading.Event()
        self._previous: dict = {}

    def __call__(self, signum, frame) -> None:
        self.received.append(signum)
        # Only the first signal takes the event's lock: a second one may arrive while the first handler holds
        # it, and the handlers run in the same thread.
        if len(self.received) == 1:
            self._event.set()
        if self.raise_interrupt:
            raise KeyboardInterrupt

    def __bool__(self) -> bool:
        return bool(self.received)

    @property
    def signal(self) -> int | None:
        return self.received[-1] if self.received else None

    @property
    def count(self) -> int:
        return len(self.received)

    def is_set(self) -> bool:
        return bool(self.received)

    def wait(self, timeout: float | None = None) -> bool:
        return self._event.wait(timeout)

    def install(self) -> StopSignals:
        """Handle the signals here from now on (the handlers before are kept for `restore`)."""
        self._previous = {sig: signal.signal(sig, self) for sig in self.signals}
        return self

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    def __enter__(self) -> StopSignals:
        return self.install()

    def __exit__(self, *exc) -> None:
        self.restore()
