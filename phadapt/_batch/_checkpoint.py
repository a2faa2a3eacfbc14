"""Completed chunks of a Monte Carlo run, saved as they finish, so that an interrupted run
continues from its last complete chunk (``monte_carlo(checkpoint_dir=...)``).

Each chunk is one ``chunk-START-STOP.npz`` (written atomically: a kill leaves it whole or
absent) holding every `Metrics` field of members ``START..STOP-1``. ``config.json``
records what the numbers depend on (members, chunk size, devices, batching, key, save
times and every array of the system, controller, sampler and solver options); a resume
with another configuration is refused, naming what differs. A chunk is recomputed with
the same compiled function on the same indices, so a resumed run is bitwise equal to an
uninterrupted one.
"""

import hashlib
import json
import pathlib
import re

import equinox as eqx
import jax
import numpy as np

from .._io import write_atomic, write_json
from ._metrics import Metrics

_CHUNK = re.compile(r"chunk-(\d{12})-(\d{12})\.npz")
_FIELDS = tuple(Metrics.__dataclass_fields__)


def _digest(leaves) -> str:
    h = hashlib.sha256()
    for leaf in leaves:
        if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(
            leaf.dtype, jax.dtypes.prng_key
        ):
            leaf = jax.random.key_data(leaf)
        a = np.asarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def fingerprint(args, n: int, size: int, devices: int, batching: str) -> dict:
    """What a run's numbers depend on (JSON): `args` is monte_carlo's tuple
    ``(system, controller, sampler, key, ts, options, settle_tol, deployment)``; the
    deployment's arrays are in the digest and its type among the types."""
    system, controller, sampler, key, ts, options, tol, deployment = args
    dynamic, static = eqx.partition(args, eqx.is_array)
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
        "arrays_sha256": _digest(jax.tree_util.tree_leaves(dynamic)),
    }


class ChunkStore:
    """The saved chunks of one run in `directory` (see the module docstring)."""

    def __init__(self, directory, config: dict):
        self.dir = pathlib.Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.dir / "config.json"
        if path.exists():
            try:
                saved = json.loads(path.read_text())
            except ValueError as err:
                raise ValueError(f"The chunk configuration {path} is corrupt: {err}.") from None
            diff = [k for k in config if saved.get(k) != config[k]]
            if diff:
                raise ValueError(
                    f"Cannot resume from {self.dir}: it was run with another "
                    f"{', '.join(diff)} ({ {k: saved.get(k) for k in diff} }); run the "
                    "same command as the interrupted run."
                )
        else:
            write_json(path, config)

    def load(self) -> dict[int, Metrics]:
        """The complete chunks, by first member index; a damaged one raises ValueError."""
        chunks = {}
        for path in sorted(self.dir.glob("chunk-*.npz")):
            match = _CHUNK.fullmatch(path.name)
            if match is None:
                continue
            start, stop = int(match[1]), int(match[2])
            try:
                with np.load(path) as data:
                    arrays = {name: data[name] for name in _FIELDS}
                    index = data["index"]
            except Exception as err:  # zipfile, KeyError, ValueError...
                raise ValueError(
                    f"The chunk file {path} is damaged ({err}); delete it to recompute it."
                ) from None
            if not np.array_equal(index, np.arange(start, stop)):
                raise ValueError(f"The chunk file {path} holds other members than its name.")
            chunks[start] = Metrics(**arrays)
        return chunks

    def save(self, start: int, metrics: Metrics) -> None:
        stop = start + int(np.asarray(metrics.status).shape[0])
        arrays = {name: np.asarray(getattr(metrics, name)) for name in _FIELDS}
        arrays["index"] = np.arange(start, stop)
        path = self.dir / f"chunk-{start:012d}-{stop:012d}.npz"
        write_atomic(path, lambda f: np.savez(f, **arrays))
