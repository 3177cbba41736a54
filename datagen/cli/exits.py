"""How a command ends when it cannot finish: one line on stderr and the exit status.

Errors a user can act on (DatagenError) and a full disk anywhere print `error: ...` and exit 2.
Ctrl-C, SIGTERM and SIGHUP (see executor.stop_signals) print one line and exit with 128 + the
signal's number (130, 143, 129, the shell's codes), after the workers are stopped and the
temporaries removed. Any other exception is a bug and keeps its traceback.
"""
from __future__ import annotations

import errno
import signal
from contextlib import contextmanager, suppress

import typer

from datagen import DatagenError
from datagen.runtime.executor import Stopped, stop_signals

FULL_DISK = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}  # no room: never a bug, always one line


@contextmanager
def user_errors(resume: str = "rerun the same command to resume"):
    try:
        with stop_signals():
            yield
    except DatagenError as e:
        typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    except OSError as e:
        if e.errno not in FULL_DISK:
            raise
        where = f"{e.filename}: " if e.filename else ""
        typer.secho(f"error: {where}cannot write: {e.strerror or e}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    except KeyboardInterrupt as e:
        # Workers are stopped and temporaries removed by then; complete shards are kept.
        signum = e.signum if isinstance(e, Stopped) else signal.SIGINT
        how = "" if signum == signal.SIGINT else f" by {signal.Signals(signum).name}"
        with suppress(OSError):  # after SIGHUP the terminal may be gone
            typer.secho(f"interrupted{how}: {resume}", fg=typer.colors.RED, err=True)
        raise typer.Exit(128 + signum)
