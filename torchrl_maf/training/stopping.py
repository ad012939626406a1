"""How a training run ends early: SIGTERM or Ctrl-C, a dead collecting worker, a failed write.

Every way out leaves one line on stderr and a conventional exit status
(:func:`one_line_errors`), and the last checkpoint whole.

**Signals.**
The first SIGINT or SIGTERM asks the run to stop at its next safe point (the end of the current
iteration: the recipe writes a checkpoint there and exits with ``128 + signal``, 130 or 143, the
shell's convention); a second one stops at once (``KeyboardInterrupt``, the checkpoint of the
last ``checkpoint.every`` is what remains). Between iterations the training state is whole, so
a checkpoint written there resumes exactly as one written on schedule.

**A dead worker** (:class:`~torchrl_maf.training.collectors.CollectorError`) found while the
trainer waited for a batch: the state is that of the last whole iteration, which
:func:`stopping` saves (if the schedule had not just saved it) before the error's line.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from torchrl_maf.policies.device import DeviceError

from .collectors import CollectorError

__all__ = ["RunStopped", "StopSignals", "one_line_errors", "stopping"]


class RunStopped(Exception):
    """The run stopped early on request; ``status`` is the process exit status to use and the
    message one line saying where and how to continue."""

    def __init__(self, message: str, *, status: int) -> None:
        super().__init__(message)
        self.status = int(status)


class StopSignals:
    """Catch SIGINT and SIGTERM while a run is in the block: the first sets :attr:`signum`
    (and prints one line), a second raises ``KeyboardInterrupt`` at once.

    Handlers are installed only in the main thread (Python allows no other) and the previous
    ones are restored on exit. A signal the process was started to ignore stays ignored (a
    shell starts its background jobs with SIGINT ignored, so a Ctrl-C meant for the foreground
    does not stop them).

    Args:
        command: the command name for the printed line.

    Example:
        >>> import os, signal
        >>> with StopSignals(command="demo") as stop:
        ...     os.kill(os.getpid(), signal.SIGTERM)  # what a scheduler sends
        ...     stop.requested, stop.name, stop.status
        (True, 'SIGTERM', 143)
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, *, command: str = "torchrl-maf train") -> None:
        self.command = command
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    @property
    def requested(self) -> bool:
        """Whether a stop was asked for."""
        return self.signum is not None

    @property
    def name(self) -> str:
        """The signal's name (``SIGTERM``), or '' before any."""
        return signal.Signals(self.signum).name if self.signum is not None else ""

    @property
    def status(self) -> int:
        """The conventional exit status of a process stopped by the signal (128 + its number)."""
        return 128 + int(self.signum or 0)

    def stopped(self, *, iteration: int, iterations: int, run_dir) -> RunStopped:
        """The :class:`RunStopped` to raise after the stop's checkpoint: one line saying where
        the run stopped and how to continue it."""
        return RunStopped(
            f"stopped by {self.name} after iteration {iteration} of {iterations}; checkpoint "
            f"{Path(run_dir) / 'checkpoint.pt'}; continue with: {self.command} resume={run_dir}",
            status=self.status,
        )

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:  # the second one: stop now
            raise KeyboardInterrupt
        self.signum = signum
        print(
            f"{self.command}: {signal.Signals(signum).name} received: stopping after this "
            "iteration with a checkpoint (send it again to stop at once)",
            file=sys.stderr,
            flush=True,
        )

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                if signal.getsignal(sig) is signal.SIG_IGN:
                    continue  # started to ignore it (SIGINT of a shell's background job): keep
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, old in self._previous.items():
            signal.signal(sig, old)
        self._previous.clear()


@contextlib.contextmanager
def stopping(
    save: Callable[[dict, int], None],
    state,
    run_dir: str | Path,
    saved: Callable[[], int],
    *,
    command: str = "torchrl-maf train",
):
    """Turn a dead collecting worker into a checkpoint and one line.

    Args:
        save: the recipe's ``save(evaluation, runs)`` (checkpoint and policy file).
        state: the run's :class:`~torchrl_maf.training.TrainingState` (its counters).
        run_dir: the run folder, for the line that says how to continue.
        saved: the iteration of the last checkpoint written.
        command: the command to continue with.

    Raises:
        CollectorError: the worker's line, followed by where the run can be continued.
    """
    try:
        yield
    except CollectorError as err:
        it = int(state.counters["iteration"])
        if err.phase == "a batch" and it > saved():  # between iterations: a whole state
            save({}, 0)
        elif it > saved():
            it = saved()  # mid-iteration: the last checkpoint is what resumes
        if (Path(run_dir) / "checkpoint.pt").exists():
            then = f"checkpoint at iteration {it}: continue with {command} resume={run_dir}"
        else:
            then = "no checkpoint was written yet: start the run again in a new run_dir"
        raise CollectorError(f"{err}; {then}", phase=err.phase) from None


def one_line_errors(command: str, fn: Callable, *args, **kwargs) -> int:
    """Call ``fn``; every expected way for it to fail becomes one line on stderr and an exit
    status: a bad value 2, a stop on request ``128 + signal`` (130 for Ctrl-C), a dead worker
    or a failed write or a tensor off the run's device 1. Returns 0 when ``fn`` returns."""
    try:
        fn(*args, **kwargs)
    except ValueError as err:  # a bad config value: one clear line, not a traceback
        print(f"{command}: {err}", file=sys.stderr)
        return 2
    except RunStopped as err:
        print(f"{command}: {err}", file=sys.stderr)
        return err.status
    except (CollectorError, DeviceError, OSError) as err:  # OSError: WriteError, the OS's refusals
        print(f"{command}: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{command}: interrupted; the last checkpoint written is kept", file=sys.stderr)
        return 130
    return 0
