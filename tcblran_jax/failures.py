"""How a run can end without finishing, other than bad input: divergence, a signal, a failed write.

Each carries a message that names the cause and what to do; the command-line wrapper
(`cli.refuse_bad_input`) prints it as one line and exits with the status of `exit_status`.
"""

from __future__ import annotations

import contextlib
import signal
import threading


class RunFailed(RuntimeError):
    """A run that ran and cannot give a result (every seed diverged); its files are kept."""

    exit_status = 1


class WriteFailed(OSError):
    """A file the run must write could not be written (a full disk, a file-size or quota limit)."""

    exit_status = 1


class Stopped(Exception):
    """The process was asked to stop (SIGINT, SIGTERM); `where` says what was saved."""

    def __init__(self, signum: int, where: str):
        self.signum = signum
        name = signal.Signals(signum).name
        super().__init__(f"stopped by {name} {where}")

    @property
    def exit_status(self) -> int:
        return 128 + self.signum  # the shell's convention: 130 for SIGINT, 143 for SIGTERM


class StopRequests:
    """The first SIGINT or SIGTERM received inside `deferred_stops` (None: none yet)."""

    signum: int | None = None


# What a stopped command says of going on: any command, not only a training run, can be stopped.
UNFINISHED = "before it finished (run it again; a training run resumes from its last checkpoint with run.resume=true)"


def _raise_stopped(signum, frame) -> None:
    raise Stopped(signum, UNFINISHED)


def stop_on_sigterm() -> None:
    """Make SIGTERM raise `Stopped` in the main thread (its default kills the process with no
    message), unless another program installed a handler of its own (a scheduler's)."""
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
        signal.signal(signal.SIGTERM, _raise_stopped)


@contextlib.contextmanager
def deferred_stops():
    """Inside the block SIGINT and SIGTERM are remembered instead of acted on, so the work in
    flight can finish and be saved: the caller checks `requests.signum`. A second SIGINT interrupts
    at once. Outside the main thread nothing is deferred, and a SIGTERM handler another program
    installed (a scheduler's) stays."""
    requests = StopRequests()
    if threading.current_thread() is not threading.main_thread():
        yield requests
        return

    def remember(signum, frame):
        if signum == signal.SIGINT and requests.signum == signal.SIGINT:
            raise KeyboardInterrupt
        requests.signum = requests.signum or signum

    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        if sig == signal.SIGTERM and signal.getsignal(sig) not in (signal.SIG_DFL, _raise_stopped):
            continue
        previous[sig] = signal.signal(sig, remember)
    try:
        yield requests
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
