"""datagen: training data for extreme relative-rotation estimation from 360-degree panoramas."""
__version__ = "0.1.0"
# Bumped when a manifest's columns or meaning change; readers refuse other versions.
FORMAT_VERSION = 2


class DatagenError(Exception):
    """An error a user can act on: the CLI prints it as one line (no traceback)."""
