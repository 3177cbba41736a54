"""The `datagen` command line: a thin layer over library functions.

Each command parses options, calls one function of the library and prints its summary.
Errors a user can act on (DatagenError) print as one line and exit with status 2.
"""
from __future__ import annotations

import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import typer

from . import DatagenError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Perspective crops of 360-degree panoramas, pairs and shards for relative-rotation learning.")


@contextmanager
def _user_errors():
    try:
        yield
    except DatagenError as e:
        typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)


def main() -> None:  # pragma: no cover - entry point
    app()


# ---- render (issue: foundation) --------------------------------------------------------------
# (filled by the render work)

# ---- pair, synth, export, stats, preview (issue: pair) ------------------------------------------
# (filled by the pair work)

# ---- train, eval, baseline (issue: loader and trainer) -------------------------------------------
# (filled by the trainer work)

# ---- verify (issue: scale out) ----------------------------------------------------------------
# (filled by the scale-out work)

# ---- demo -------------------------------------------------------------------------------------
# (filled by the render work)
