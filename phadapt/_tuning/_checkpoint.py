"""The tuning checkpoint: ONE sealed file (`phadapt._batch._checkpoint`: atomic, its
format named, metadata and payload under one SHA-256), replaced at each save, so a kill
leaves the old one or the new one. Its metadata are the run's configuration, the step
and the loss history; its payload the ``eqx.tree_serialise_leaves`` bytes of the
parameters and optimizer state."""

import io
import math
import pathlib

import equinox as eqx

from .._batch import identity, read_sealed, refuse_other, write_sealed
from .._io import json_safe

CHECKPOINT_NAME = "checkpoint.eqx"
_KIND = "tuning"


def checkpoint_path(directory) -> pathlib.Path:
    return pathlib.Path(directory) / CHECKPOINT_NAME


def closed_loop_identity(system, controller) -> dict:
    """What identifies the closed loop a checkpoint was tuned on: the system and the
    controller whole (`identity`: every field, static or not, nested)."""
    return {"system": identity(system), "controller": identity(controller)}


def save_checkpoint(directory, params, opt_state, history, step, meta):
    buffer = io.BytesIO()
    eqx.tree_serialise_leaves(buffer, (params, opt_state))
    metadata = {**meta, "step": step, "loss_history": history}
    write_sealed(checkpoint_path(directory), _KIND, metadata, buffer.getvalue())


def read_checkpoint(path: pathlib.Path):
    """``(header, payload)`` of a checkpoint file, verified; ValueError naming the file."""
    header, payload = read_sealed(path, _KIND)
    history = header.get("loss_history")
    consistent = (
        isinstance(history, list)
        and all(type(v) in (int, float) and math.isfinite(v) for v in history)
        and header.get("step") == len(history)
    )
    if not consistent:
        raise ValueError(
            f"The checkpoint {path} is corrupt or incomplete (its step does not match its "
            "loss history); start a new run."
        )
    return header, payload


def load_checkpoint(directory, params, opt_state, meta, steps):
    path = checkpoint_path(directory)
    if not path.exists():
        raise ValueError(f"No checkpoint to resume in {directory} (expected {path}).")
    saved, payload = read_checkpoint(path)
    refuse_other(saved, json_safe(meta), path)
    if steps < saved["step"]:
        raise ValueError(
            f"Cannot resume from {path}: it is at step {saved['step']} and this run asks "
            f"for steps={steps}; a resume continues to a count >= {saved['step']}."
        )
    try:
        params, opt_state = eqx.tree_deserialise_leaves(
            io.BytesIO(payload), (params, opt_state)
        )
    except Exception as err:  # equinox/numpy raise several kinds here
        raise ValueError(f"The checkpoint {path} does not fit this run: {err}") from None
    return params, opt_state, saved["loss_history"], saved["step"]
