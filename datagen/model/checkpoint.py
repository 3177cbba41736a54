"""A run folder's model files: checkpoint.pt (state) and config.json (options), and the model they rebuild.

A checkpoint holds only tensors, numbers, strings, None, and lists, tuples and dicts of them, and is
read with `torch.load(weights_only=True)`: a run folder from someone else cannot run code here. The
state is checked against that rule when it is saved, so a checkpoint we write is always one we can read.
"""
from __future__ import annotations

import io
import math
import os
import pickle
import re
from typing import Any

import numpy as np
import torch

from datagen import DatagenError, storage
from datagen.model.model import RotationModel

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.json"
# What evaluation needs; training's resume needs these and the optimiser's (see train.RESUME_KEYS).
MODEL_KEYS = ("model", "config", "step")

_PLAIN = (bool, int, float, str, bytes, type(None), torch.Tensor)


def build_model(config: dict) -> RotationModel:
    """The model of a run's configuration (image_size; feat_channels, skips, zdim, encoder_pass with
    their defaults; the weights do not depend on encoder_pass)."""
    return RotationModel(image_size=config["image_size"], feat_channels=config.get("feat_channels", 32),
                         skips=config.get("skips", False), zdim=config.get("zdim", 512),
                         encoder_pass=config.get("encoder_pass", "separate"), width=config.get("width", 1.0))


def plain_state(obj: Any, where: str = "state") -> Any:
    """`obj` as plain data a weights-only load accepts: numpy scalars become Python numbers; any
    other object is refused (naming where it sits), so that nothing unloadable is ever saved."""
    if isinstance(obj, _PLAIN):
        return obj
    if isinstance(obj, np.generic) and obj.dtype.kind in "biuf":
        return obj.item()
    if isinstance(obj, dict):  # OrderedDict (module state) stays an OrderedDict
        return type(obj)((k, plain_state(v, f"{where}[{k!r}]")) for k, v in obj.items())
    if isinstance(obj, (list, tuple)):
        return type(obj)(plain_state(v, f"{where}[{i}]") for i, v in enumerate(obj))
    raise DatagenError(f"checkpoint: {where} is a {type(obj).__name__}; a checkpoint holds only tensors, "
                       f"numbers, strings, lists and dicts")


def save_checkpoint(path: str | os.PathLike, state: dict) -> None:
    """torch.save into memory, then one atomic write: a crash never leaves half a checkpoint."""
    buf = io.BytesIO()
    torch.save(plain_state(state), buf)
    storage.write_bytes(path, buf.getvalue())


def _first_line(e: BaseException) -> str:
    return next((ln.strip() for ln in str(e).splitlines() if ln.strip()), type(e).__name__)


def load_checkpoint(path: str | os.PathLike, map_location="cpu", keys: tuple[str, ...] = MODEL_KEYS) -> dict:
    """A checkpoint's state, loaded without running any code from the file; it must hold `keys`."""
    if not storage.exists(path):
        raise DatagenError(f"{path}: no checkpoint")
    data = storage.read_bytes(path)
    try:
        state = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        # torch's message spans many lines; the object it refused is the useful part.
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(e))
        what = f"a pickled object ({found.group(1)})" if found else "pickled code or data other than tensors"
        raise DatagenError(f"{path}: refused to load: it holds {what}, not only tensors and plain data, "
                           f"and loading it could run code") from None
    except Exception as e:  # torch raises several types for a damaged file
        raise DatagenError(f"{path}: unreadable checkpoint: {_first_line(e)}") from None
    if not isinstance(state, dict):
        raise DatagenError(f"{path}: not a datagen checkpoint (a {type(state).__name__}, not a dict)")
    missing = [k for k in keys if k not in state]
    if missing:
        raise DatagenError(f"{path}: not a datagen checkpoint (no {', '.join(missing)})")
    if "config" in keys and (not isinstance(state["config"], dict) or "image_size" not in state["config"]):
        raise DatagenError(f"{path}: not a datagen checkpoint (its config has no image_size)")
    return state


def _kind_ok(value, default) -> bool:
    """`value` has the type the option's default has (an int counts for a float; bool is not a number)."""
    if default is None:  # epochs, steps: unset or a count
        return value is None or (type(value) is int and value >= 0)
    if isinstance(default, bool):
        return type(value) is bool
    if isinstance(default, int):
        return type(value) is int
    if isinstance(default, float):
        return type(value) in (int, float) and math.isfinite(value)
    return type(value) is type(default)


def check_resume_state(path, state: dict, defaults: dict) -> None:
    """A checkpoint's step, epoch, RNG state and options (`defaults`: each option's default, whose
    type it must have) are of the types training writes, or a one-line DatagenError (a hand-edited
    or foreign checkpoint must not crash deep inside `train --resume`)."""
    for k in ("step", "epoch"):
        if type(state[k]) is not int or state[k] < 0:
            raise DatagenError(f"{path}: {k} {state[k]!r} is not a count; not a checkpoint datagen wrote")
    if not isinstance(state["rng"], torch.Tensor) or state["rng"].dtype != torch.uint8:
        raise DatagenError(f"{path}: rng is not a byte tensor; not a checkpoint datagen wrote")
    for k, v in state["config"].items():
        if k in defaults and not _kind_ok(v, defaults[k]):
            want = "a count or null" if defaults[k] is None else f"a {type(defaults[k]).__name__}"
            raise DatagenError(f"{path}: option {k} is {v!r}, expected {want}; not a checkpoint datagen wrote")


def model_from_checkpoint(path: str | os.PathLike, state: dict) -> RotationModel:
    """The model of a loaded checkpoint `state` (read from `path`), with its weights."""
    try:
        model = build_model(state["config"])
        model.load_state_dict(state["model"])
    except (RuntimeError, ValueError, TypeError, KeyError) as e:
        raise DatagenError(f"{path}: its weights do not fit its configuration: {_first_line(e)}") from None
    return model
