"""Checkpoints: one sealed-file format for the Monte Carlo chunks and the tuning state.

A sealed file is written atomically (a kill leaves it whole or absent). Its first line
names the format and what the file holds (its kind), its second is the seal (the length
and SHA-256 of the rest), its third JSON metadata and the rest the payload bytes; the
digest covers metadata and payload, so an edited field is refused as a truncation is.
What a run's numbers depend on is recorded as JSON (`identity`: every field, static or
not, of every input, arrays by value or digest, functions by name, source and closure); a
resume with another one is refused, naming the input and the fields that differ
(`refuse_other`).

A Monte Carlo run with ``monte_carlo(checkpoint_dir=...)`` saves each completed chunk as
one ``chunk-START-STOP.ckpt`` (payload: the ``.npz`` of every `Metrics` field of members
``START..STOP-1``; metadata: those members and the SHA-256 of the run's configuration),
and ``config.json`` records that configuration (`fingerprint`: members, chunk size,
devices, batching and the whole system, controller, sampler, key, save times, solver
options, settling tolerance and deployment). A chunk of another run, or whose fields
have other shapes or dtypes than this run's, is refused naming the file and field. A chunk is recomputed with the same compiled function on the same
indices, so a resumed run is bitwise equal to an uninterrupted one.
"""

import dataclasses
import enum
import functools
import hashlib
import inspect
import io
import json
import math
import pathlib
import re
import types
import typing

import jax
import numpy as np

from .._io import json_safe, write_atomic, write_json
from ._metrics import Metrics

#: The first line of every sealed file starts with it (a new layout, a new number).
FORMAT = "phadapt-checkpoint 5"

_CHUNK = re.compile(r"chunk-(\d{12})-(\d{12})\.ckpt")
_FIELDS = tuple(Metrics.__dataclass_fields__)
#: Arrays up to this size are described by value (`identity`), larger ones by digest.
_SHOWN = 16
#: A memory address in a repr, which differs from process to process.
_ADDRESS = re.compile(rb" at 0x[0-9a-fA-F]+")
#: Description keys that are not fields: left out of the path of a difference.
_SKIPPED = ("dict", "state", "closure")


def _key_data(leaf):
    if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(leaf)
    return leaf


def key_json(key) -> list[int]:
    """A ``jax.random.key``'s data as a JSON list: what a result or checkpoint records of
    its draws (equal keys, equal lists)."""
    return np.asarray(_key_data(key)).reshape(-1).tolist()


def _array_identity(leaf) -> dict:
    a = np.asarray(_key_data(leaf))
    described = {"array": str(a.dtype), "shape": list(a.shape)}
    if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        described["key"] = str(jax.random.key_impl(leaf))
    if a.size <= _SHOWN and a.dtype.kind in "biuf":
        # Small arrays by value, so that a refusal can say what changed.
        described["values"] = [identity(v) for v in a.reshape(-1).tolist()]
    else:
        h = hashlib.sha256(np.ascontiguousarray(a).tobytes())
        described["sha256"] = h.hexdigest()
    return described


def _function_identity(fn, seen) -> dict:
    """A function by its qualified name, a SHA-256 of its source (of its code where the
    source is not at hand) and what it closes over: stable across processes."""
    fn = inspect.unwrap(fn)
    try:
        code = inspect.getsource(fn).encode()
    except (OSError, TypeError):  # built in, or defined at a prompt
        compiled = getattr(fn, "__code__", None)
        code = repr(fn).encode()
        if compiled is not None:
            code = compiled.co_code + repr(compiled.co_consts).encode()
    described = {
        "function": f"{getattr(fn, '__module__', None)}.{getattr(fn, '__qualname__', fn)}",
        "source_sha256": hashlib.sha256(_ADDRESS.sub(b"", code)).hexdigest(),
    }
    cells = getattr(fn, "__closure__", None) or ()
    names = getattr(getattr(fn, "__code__", None), "co_freevars", ())
    closure = {}
    for name, cell in zip(names, cells, strict=False):
        try:
            closure[name] = _identity(cell.cell_contents, seen)
        except ValueError:  # an empty cell
            closure[name] = None
    if closure:
        described["closure"] = closure
    defaults = (getattr(fn, "__defaults__", None), getattr(fn, "__kwdefaults__", None))
    if any(d is not None for d in defaults):
        described["defaults"] = _identity(list(defaults), seen)
    return described


def identity(obj):
    """`obj` described as plain JSON, every part of it that can change a number: every
    field, static or not, of a dataclass or `eqx.Module` (nested), Python numbers and
    strings, arrays (dtype, shape and their values or a SHA-256 of their bytes; keys by
    their data) and functions (qualified name, source digest and closure). Equal inputs
    give equal descriptions in every process; a resume compares them (`refuse_other`)."""
    return _identity(obj, set())


def _identity(obj, seen):
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, np.ndarray | np.generic | jax.Array):
        return _array_identity(obj)
    if isinstance(obj, int):
        return obj
    if isinstance(obj, float):
        # nan != nan and -0.0 == 0.0: described by name, so that equal means equal.
        if math.isfinite(obj) and (obj != 0 or math.copysign(1.0, obj) > 0):
            return obj
        return {"float": repr(obj)}
    if isinstance(obj, enum.Enum):
        return {"enum": f"{type(obj).__qualname__}.{obj.name}"}
    if isinstance(obj, type):
        return {"class": f"{obj.__module__}.{obj.__qualname__}"}
    if isinstance(obj, types.ModuleType):  # e.g. in a closure: by name, not its contents
        return {"module": obj.__name__}
    if id(obj) in seen:  # a cycle: named, not followed
        return {"cycle": type(obj).__qualname__}
    seen = seen | {id(obj)}
    if isinstance(obj, list | tuple):
        return [_identity(v, seen) for v in obj]
    if isinstance(obj, dict):
        return {"dict": {str(k): _identity(v, seen) for k, v in sorted(obj.items(), key=str)}}
    if dataclasses.is_dataclass(obj):
        described = {"type": f"{type(obj).__module__}.{type(obj).__qualname__}"}
        for field in dataclasses.fields(obj):
            described[field.name] = _identity(getattr(obj, field.name, None), seen)
        return described
    if isinstance(obj, functools.partial):
        parts = [obj.func, list(obj.args), dict(obj.keywords)]
        return {"partial": _identity(parts, seen)}
    if inspect.ismethod(obj):
        return {"method": _identity(obj.__func__, seen), "self": _identity(obj.__self__, seen)}
    if inspect.isfunction(obj) or inspect.isbuiltin(obj) or hasattr(obj, "__wrapped__"):
        return _function_identity(obj, seen)
    name = f"{type(obj).__module__}.{type(obj).__qualname__}"
    state = getattr(obj, "__dict__", None)
    if state:  # e.g. jax.custom_jvp: its function and rules
        return {"object": name, "state": _identity(dict(state), seen)}
    return {"object": name, "repr": _ADDRESS.sub(b"", repr(obj).encode()).decode()}


def identity_sha256(described) -> str:
    """One SHA-256 of an `identity` (what a chunk carries of its run)."""
    return hashlib.sha256(json.dumps(described, sort_keys=True).encode()).hexdigest()


def differences(saved, wanted, path=()) -> list[tuple[str, object, object]]:
    """The leaves where two `identity` descriptions differ: ``(dotted path, saved,
    wanted)``, the path through fields and items only."""
    leaf = isinstance(saved, dict) and ("array" in saved or "function" in saved)
    if isinstance(saved, dict) and isinstance(wanted, dict) and not leaf:
        if saved.get("type") != wanted.get("type"):
            return [(".".join(path), saved.get("type"), wanted.get("type"))]
        found = []
        for key in sorted(set(saved) | set(wanted), key=str):
            step = path if key in _SKIPPED else (*path, str(key))
            found += differences(saved.get(key), wanted.get(key), step)
        return found
    if isinstance(saved, list) and isinstance(wanted, list) and len(saved) == len(wanted):
        found = []
        for i, (a, b) in enumerate(zip(saved, wanted, strict=True)):
            found += differences(a, b, (*path, str(i)))
        return found
    return [] if saved == wanted else [(".".join(path), saved, wanted)]


def _shown(value) -> str:
    if isinstance(value, dict) and "float" in value:
        return value["float"]
    if isinstance(value, dict) and "values" in value:
        values = [float(v["float"]) if isinstance(v, dict) else v for v in value["values"]]
        return repr(values[0] if value["shape"] == [] else values)
    if isinstance(value, dict):
        for key in ("type", "function", "object", "class", "enum"):
            if key in value:
                name = str(value[key]).rsplit(".", 1)[-1]
                return f"{name} #{value['source_sha256'][:8]}" if key == "function" else name
        if "sha256" in value:
            return f"{value['array']}{tuple(value['shape'])} #{value['sha256'][:8]}"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def refuse_other(saved: dict, wanted: dict, where) -> None:
    """Refuse to resume from `where` when the `saved` identity differs from the `wanted`
    one, naming each setting that differs and, inside it, the fields that changed."""
    parts = []
    for key in wanted:
        changed = differences(saved.get(key), wanted[key])
        if changed:
            shown = "; ".join(
                f"{p + ' ' if p else ''}{_shown(a)} -> {_shown(b)}" for p, a, b in changed[:3]
            )
            more = f"; {len(changed) - 3} more" if len(changed) > 3 else ""
            parts.append(f"another {key} ({shown}{more})")
    if parts:
        raise ValueError(
            f"Cannot resume from {where}: it was run with {', '.join(parts)}; run the "
            "same command as the interrupted run."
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


#: What `fingerprint` describes of monte_carlo's inputs, in the order of its `args`.
INPUTS = (
    "system",
    "controller",
    "sampler",
    "key",
    "ts",
    "solver_options",
    "settle_tol",
    "deployment",
)


def fingerprint(args, n: int, size: int, devices: int, batching: str) -> dict:
    """What a run's numbers depend on (JSON): `args` is monte_carlo's tuple
    ``(system, controller, sampler, key, ts, options, settle_tol, deployment)``, each
    described whole (`identity`) under its own name, so a refused resume names it."""
    described = {name: identity(value) for name, value in zip(INPUTS, args, strict=True)}
    return {
        "n": int(n),
        "chunk": int(size),
        "devices": int(devices),
        "batching": batching,
        **described,
    }


def metrics_layout(dims: dict[str, int]) -> dict[str, tuple]:
    """Each `Metrics` field's ``(shape per member, dtypes it may have, their kind)``,
    read from its annotation; `dims` sizes its named axes (``k``: degrees of freedom,
    ``m``: parameters, ``t``: save times)."""
    hints = typing.get_type_hints(Metrics)
    return {
        name: (
            tuple(dims[d] for d in hints[name].dim_str.split()),
            hints[name].dtypes,
            hints[name].dtype.__name__.lower(),
        )
        for name in _FIELDS
    }


class ChunkStore:
    """The saved chunks of one run in `directory` (see the module docstring): `config`
    is the run's `fingerprint`, `dims` the sizes of `metrics_layout`."""

    def __init__(self, directory, config: dict, dims: dict[str, int]):
        self.dir = pathlib.Path(directory)
        self.config = config
        self.digest = identity_sha256(config)
        self.layout = metrics_layout(dims)
        path = self.dir / "config.json"
        if path.exists():
            try:
                saved = json.loads(path.read_text())
            except ValueError as err:
                raise ValueError(f"The chunk configuration {path} is corrupt: {err}.") from None
            if not isinstance(saved, dict):
                raise ValueError(
                    f"The chunk configuration {path} is not a JSON object (it holds a "
                    f"{type(saved).__name__}); delete the folder to start a new run."
                )
            refuse_other(saved, config, self.dir)
        else:
            self.dir.mkdir(parents=True, exist_ok=True)
            write_json(path, config)

    def load(self) -> dict[int, Metrics]:
        """The complete chunks, by first member index; a damaged or foreign one, or one
        whose fields are not those of this run, raises ValueError naming the file."""
        chunks, dtypes = {}, {}
        for path in sorted(self.dir.glob("chunk-*.ckpt")):
            match = _CHUNK.fullmatch(path.name)
            if match is None:
                continue
            start, stop = int(match[1]), int(match[2])
            try:
                metadata, payload = read_sealed(path, "chunk")
                with np.load(io.BytesIO(payload), allow_pickle=False) as data:
                    arrays = {name: data[name] for name in _FIELDS}
            except Exception as err:  # ValueError, zipfile, KeyError...
                raise ValueError(
                    f"The chunk file {path} is damaged ({err}); delete it to recompute it."
                ) from None
            if metadata.get("members") != [start, stop] or stop <= start:
                raise ValueError(f"The chunk file {path} holds other members than its name.")
            if metadata.get("run") != self.digest:
                raise ValueError(
                    f"The chunk file {path} belongs to another run (its fingerprint is not "
                    "this run's config.json): delete it to recompute it."
                )
            for name, array in arrays.items():
                shape, kinds, kind = self.layout[name]
                dtype = dtypes.setdefault(name, array.dtype)
                if array.shape != (stop - start, *shape) or array.dtype.name not in kinds:
                    raise ValueError(
                        f"The chunk file {path} holds a field `{name}` of shape "
                        f"{array.shape} and dtype {array.dtype}, this run expects "
                        f"{(stop - start, *shape)} of a {kind} dtype; delete it to "
                        "recompute it."
                    )
                if array.dtype != dtype:
                    raise ValueError(
                        f"The chunk file {path} holds a field `{name}` of dtype "
                        f"{array.dtype}, the run's other chunks {dtype}; delete it to "
                        "recompute it."
                    )
            chunks[start] = Metrics(**arrays)
        return chunks

    def save(self, start: int, metrics: Metrics) -> None:
        stop = start + int(np.asarray(metrics.status).shape[0])
        buffer = io.BytesIO()
        np.savez(buffer, **{name: np.asarray(getattr(metrics, name)) for name in _FIELDS})
        metadata = {"members": [start, stop], "run": self.digest}
        path = self.dir / f"chunk-{start:012d}-{stop:012d}.ckpt"
        write_sealed(path, "chunk", metadata, buffer.getvalue())
