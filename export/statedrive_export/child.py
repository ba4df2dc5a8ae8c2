"""The child processes the training side starts (the ``statedrive`` binary): one way to start them.

Owns `run`, the only place a ``statedrive`` child is started, and `ended`,
the words for how one ended. A child dies with its parent: on Linux it asks
the kernel for SIGTERM when the parent dies (``PR_SET_PDEATHSIG``, kept
across ``exec``), so a parent killed even by SIGKILL leaves no binary behind
writing into a folder nobody will clean; a parent that is told to stop
(SIGTERM, Ctrl-C: `terminate_on_sigterm` turns SIGTERM into an exception)
kills the child itself before its own clean-up runs. A child that fails is
reported, never silent: `ChildError` names the command and its exit status or
signal. Nothing here reads the child's output beyond what the caller asks for.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

from .errors import ExportError, one_line

#: ``prctl`` option: the signal a process gets when its parent dies (linux/prctl.h).
PR_SET_PDEATHSIG = 1


class ChildError(ExportError):
    """A child process that failed or was killed: the message names it and how."""


class Terminated(BaseException):
    """SIGTERM arrived: raised where the program is, so ``finally`` blocks run
    and a child being waited for is killed (as with Ctrl-C)."""


def terminate_on_sigterm() -> None:
    """Make SIGTERM raise `Terminated` in the main thread from now on."""

    def handler(signum: int, frame: FrameType | None) -> None:
        raise Terminated()

    signal.signal(signal.SIGTERM, handler)


def _die_with_parent() -> None:  # pragma: no cover (runs in the child, between fork and exec)
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        # The parent may have died before the prctl: then there is nobody to wait for us.
        if os.getppid() == 1:
            os._exit(143)


def ended(returncode: int) -> str:
    """How a child ended: ``exit status 3`` or ``killed by SIGKILL``."""
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = f"signal {-returncode}"
        return f"killed by {name}"
    return f"exit status {returncode}"


def run(argv: Sequence[str | Path], *, capture: bool) -> subprocess.CompletedProcess[str]:
    """Run ``argv`` to its end; its stdout and stderr captured (text) or passed through.

    The child dies with this process; an exception while waiting (Ctrl-C,
    `Terminated`) kills it before the exception goes on. A binary that cannot
    be started is a `ChildError` naming it.
    """
    args = [str(a) for a in argv]
    try:
        return subprocess.run(args, check=False, capture_output=capture, text=True, preexec_fn=_die_with_parent)
    except OSError as e:
        raise ChildError(f"{args[0]}: cannot start it ({one_line(e)})") from None


def failure(argv: Sequence[str | Path], done: subprocess.CompletedProcess[str]) -> str:
    """One line for a child that did not succeed: the command (binary and
    subcommand), how it ended, and its last stderr line when it was captured."""
    words = " ".join(str(a) for a in list(argv)[:3])
    if isinstance(done.stderr, str):
        lines = done.stderr.strip().splitlines()
        said = f": {one_line(lines[-1])}" if lines else ", with no message"
    else:
        said = " (any message it printed is above)"
    return f"{words}: {ended(done.returncode)}{said}"
