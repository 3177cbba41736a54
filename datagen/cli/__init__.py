"""The command line: `datagen` (app.py), the render command's options (render.py), how a command ends (exits.py)."""
from datagen.cli.app import app

__all__ = ["app"]
