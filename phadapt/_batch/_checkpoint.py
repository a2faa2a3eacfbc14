"""Checkpoints: one sealed-file format for the Monte Carlo chunks and the tuning state.

A sealed file is written atomically (a kill leaves it whole or absent). Its first line
names the format and what the file holds (its kind), its second is the seal (the length
and SHA-256 of the rest), its third JSON metadata and the rest the payload bytes; the
digest covers metadata and payload, so an edited field is refused as a truncation is.
What a run's numbers depend on is recorded as JSON (types, sizes and one SHA-256 of every
array, `arrays_sha256`); a resume with another one is refused, naming what differs
(`refuse_other`).

A Monte Carlo run with ``monte_carlo(checkpoint_dir=...)`` saves each completed chunk as
one ``chunk-START-STOP.ckpt`` (payload: the ``.npz`` of every `Metrics` field of members
``START..STOP-1``), and ``config.json`` records its configuration (members, chunk size,
devices, batching, key, save times and every array of the system, controller, sampler
and solver options). A chunk is recomputed with the same compiled function on the same
indices, so a resumed run is bitwise equal to an uninterrupted one.
"""

import hashlib
import io
import json
import pathlib
import re

import equinox as eqx
import jax
import numpy as np

from .._io import json_safe, write_atomic, write_json
from ._metrics import Metrics

#: The first line of every sealed file starts with it (a new layout, a new number).
FORMAT = "phadapt-checkpoint 4"

_CHUNK = re.compile(r"chunk-(\d{12})-(\d{12})\.ckpt")
_FIELDS = tuple(Metrics.__dataclass_fields__)


def _key_data(leaf):
    if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(leaf)
    return leaf


def key_json(key) -> list[int]:
    """A ``jax.random.key``'s data as a JSON list: what a result or checkpoint records of
    its draws (equal keys, equal lists)."""
    return np.asarray(_key_data(key)).reshape(-1).tolist()


def arrays_sha256(tree) -> str:
    """One SHA-256 of every array of `tree` (dtype, shape and bytes; keys by their data)."""
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(eqx.filter(tree, eqx.is_array)):
        a = np.asarray(_key_data(leaf))
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def refuse_other(saved: dict, wanted: dict, where) -> None:
    """Refuse to resume from `where` when the `saved` identity differs from the `wanted`
    one, naming the fields that differ."""
    diff = [k for k in wanted if saved.get(k) != wanted[k]]
    if diff:
        raise ValueError(
            f"Cannot resume from {where}: it was run with another {', '.join(diff)} "
            f"({ {k: saved.get(k) for k in diff} }), this run asks for "
            f"{ {k: wanted[k] for k in diff} }; run the same command as the interrupted run."
        )


def _head(kind: str) -> bytes:
    return f"{FORMAT} {kind}\n".encode()


def write_sealed(path, kind: str, metadata: dict, payload: bytes) -> pathlib.Path:
    """Write one sealed file of `kind` (module docstring) atomically."""
    body = json.dumps(json_safe(metadata), allow_nan=False, sort_keys=True).encode()
    digest = hashlib.sha256(body + b"\n" + payload).hexdigest()
    seal = json.dumps({"sha256": digest, "payload_bytes": len(payload)}).encode()
    data = _head(kind) + seal + b"\n" + body + b"\n" + payload
    return write_atomic(path, lambda f: f.write(data))


def read_sealed(path, kind: str) -> tuple[dict, bytes]:
    """``(metadata, payload)`` of a sealed file of `kind`, verified; `ValueError` naming
    the file when it cannot be read, is of another kind or version, or is corrupt."""
    path = pathlib.Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ValueError(f"Cannot read the checkpoint {path}: {err}.") from None
    head = _head(kind)
    if not data.startswith(head):
        raise ValueError(
            f"{path} is not a phadapt {kind} checkpoint of this version ({FORMAT}); start "
            "a new run (drop --resume) or pass --overwrite."
        )
    seal, _, rest = data[len(head) :].partition(b"\n")
    body, _, payload = rest.partition(b"\n")
    corrupt = ValueError(
        f"The checkpoint {path} is corrupt or incomplete (its length or checksum does not "
        "match its metadata); start a new run."
    )
    try:
        seal, metadata = json.loads(seal), json.loads(body)
    except ValueError:
        raise corrupt from None
    sealed = (
        isinstance(seal, dict)
        and isinstance(metadata, dict)
        and seal.get("payload_bytes") == len(payload)
        and seal.get("sha256") == hashlib.sha256(body + b"\n" + payload).hexdigest()
    )
    if not sealed:
        raise corrupt
    return metadata, payload


def fingerprint(args, n: int, size: int, devices: int, batching: str) -> dict:
    """What a run's numbers depend on (JSON): `args` is monte_carlo's tuple
    ``(system, controller, sampler, key, ts, options, settle_tol, deployment)``; the
    deployment's arrays are in the digest and its type among the types."""
    system, controller, sampler, key, ts, options, tol, deployment = args
    types = [type(x).__name__ for x in (system, controller, sampler, options.solver)]
    types.append(type(deployment).__name__)
    return {
        "n": int(n),
        "chunk": int(size),
        "devices": int(devices),
        "batching": batching,
        "types": types + [type(options.stepsize_controller).__name__],
        "max_steps": int(options.max_steps),
        "num_save": int(np.asarray(ts).shape[0]),
        "arrays_sha256": arrays_sha256(args),
    }


class ChunkStore:
    """The saved chunks of one run in `directory` (see the module docstring)."""

    def __init__(self, directory, config: dict):
        self.dir = pathlib.Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.config = config
        path = self.dir / "config.json"
        if path.exists():
            try:
                saved = json.loads(path.read_text())
            except ValueError as err:
                raise ValueError(f"The chunk configuration {path} is corrupt: {err}.") from None
            refuse_other(saved, config, self.dir)
        else:
            write_json(path, config)

    def load(self) -> dict[int, Metrics]:
        """The complete chunks, by first member index; a damaged one raises ValueError."""
        chunks = {}
        for path in sorted(self.dir.glob("chunk-*.ckpt")):
            match = _CHUNK.fullmatch(path.name)
            if match is None:
                continue
            start, stop = int(match[1]), int(match[2])
            try:
                metadata, payload = read_sealed(path, "chunk")
                with np.load(io.BytesIO(payload)) as data:
                    arrays = {name: data[name] for name in _FIELDS}
            except Exception as err:  # ValueError, zipfile, KeyError...
                raise ValueError(
                    f"The chunk file {path} is damaged ({err}); delete it to recompute it."
                ) from None
            if metadata.get("members") != [start, stop]:
                raise ValueError(f"The chunk file {path} holds other members than its name.")
            refuse_other(metadata.get("config", {}), self.config, path)
            chunks[start] = Metrics(**arrays)
        return chunks

    def save(self, start: int, metrics: Metrics) -> None:
        stop = start + int(np.asarray(metrics.status).shape[0])
        buffer = io.BytesIO()
        np.savez(buffer, **{name: np.asarray(getattr(metrics, name)) for name in _FIELDS})
        metadata = {"members": [start, stop], "config": self.config}
        path = self.dir / f"chunk-{start:012d}-{stop:012d}.ckpt"
        write_sealed(path, "chunk", metadata, buffer.getvalue())
