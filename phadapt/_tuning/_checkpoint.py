"""The tuning checkpoint: ONE file, replaced atomically, so a kill leaves the old one or
the new one. Its first line names the format, its second is JSON metadata (the run's
configuration, the step, the loss history, the length and SHA-256 of the rest), and the
rest is the ``eqx.tree_serialise_leaves`` bytes of ``(params, opt_state)``."""

import hashlib
import io
import json
import pathlib

import equinox as eqx
import jax
import numpy as np

from .._io import json_safe, write_atomic

CHECKPOINT_NAME = "checkpoint.eqx"
_MAGIC = b"phadapt-tuning-checkpoint 3\n"


def checkpoint_path(directory) -> pathlib.Path:
    return pathlib.Path(directory) / CHECKPOINT_NAME


def closed_loop_identity(system, controller) -> dict:
    """What identifies the closed loop a checkpoint was tuned on: the types, the
    parameter names and a SHA-256 of every array of the system and controller."""
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(eqx.filter((system, controller), eqx.is_array)):
        a = np.asarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return {
        "system": type(system).__name__,
        "controller": type(controller).__name__,
        "dof": int(system.dof),
        "parameter_names": list(system.parameter_names),
        "arrays_sha256": h.hexdigest(),
    }


def save_checkpoint(directory, params, opt_state, history, step, meta):
    buffer = io.BytesIO()
    eqx.tree_serialise_leaves(buffer, (params, opt_state))
    payload = buffer.getvalue()
    header = {**meta, "step": step, "loss_history": history}
    body = json.dumps(json_safe(header), allow_nan=False, sort_keys=True).encode()
    # The digest covers the metadata too: an edited loss history is refused.
    digest = hashlib.sha256(body + b"\n" + payload).hexdigest()
    line = json.dumps({"sha256": digest, "payload_bytes": len(payload)}).encode()
    write_atomic(
        checkpoint_path(directory),
        lambda f: f.write(_MAGIC + line + b"\n" + body + b"\n" + payload),
    )


def read_checkpoint(path: pathlib.Path):
    """``(header, payload)`` of a checkpoint file, verified; ValueError naming the file."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ValueError(f"Cannot read the checkpoint {path}: {err}.") from None
    if not data.startswith(_MAGIC):
        raise ValueError(
            f"{path} is not a phadapt tuning checkpoint (or was written by another version);"
            " start a new run (drop --resume) or pass --overwrite."
        )
    seal, _, rest = data[len(_MAGIC) :].partition(b"\n")
    body, _, payload = rest.partition(b"\n")
    corrupt = ValueError(
        f"The checkpoint {path} is corrupt or incomplete (its length, checksum or step "
        "does not match its metadata); start a new run."
    )
    try:
        seal, header = json.loads(seal), json.loads(body)
    except ValueError:
        raise corrupt from None
    complete = (
        isinstance(seal, dict)
        and isinstance(header, dict)
        and seal.get("payload_bytes") == len(payload)
        and seal.get("sha256") == hashlib.sha256(body + b"\n" + payload).hexdigest()
        and isinstance(header.get("loss_history"), list)
        and all(isinstance(v, int | float) for v in header["loss_history"])
        and header.get("step") == len(header["loss_history"])
    )
    if not complete:
        raise corrupt
    return header, payload


def load_checkpoint(directory, params, opt_state, meta, steps):
    path = checkpoint_path(directory)
    if not path.exists():
        raise ValueError(f"No checkpoint to resume in {directory} (expected {path}).")
    saved, payload = read_checkpoint(path)
    for key, value in json_safe(meta).items():
        if saved.get(key) != value:
            raise ValueError(
                f"Cannot resume from {path}: it was run with {key}={saved.get(key)!r}, "
                f"this run asks for {value!r}."
            )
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
