"""A resume adopts only what its own run wrote: the Monte Carlo fingerprint covers every
field of every input (and names the one that changed), each chunk carries its run's
digest and is checked field by field, and the tuning checkpoint knows its closed loop and
seals its history."""

import copy
import dataclasses
import io
import math
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TUNE, Killed, kill_at
from hypothesis import given, settings, strategies as st

import phadapt
from phadapt._batch._checkpoint import (
    ChunkStore,
    fingerprint,
    identity,
    identity_sha256,
    read_sealed,
    refuse_other,
    write_sealed,
)
from phadapt._batch._engine import run_chunks
from phadapt._tuning import tune
from phadapt._tuning._checkpoint import checkpoint_path
from phadapt.cli import main

MC = dict(key=jax.random.key(3), t1=0.5, num_save=3, progress=False, chunk=2)


# -- the fingerprint: every field of every input ------------------------------------------


def fingerprinted_inputs():
    """monte_carlo's inputs, as `fingerprint` takes them: a sampled deployment with a
    sensor, actuator limits and a disturbance, and a robust adaptation law, so every
    kind of field (arrays, static ints, floats and strings, nested modules) is there."""
    system = phadapt.planar_2r()
    law = phadapt.AdaptivePH(
        system,
        phadapt.paper_trajectory(),
        phadapt.paper_gains(),
        phadapt.SigmaModification(0.1),
    )
    sensor = phadapt.Sensor(0.001, 4096, "filtered", 0.01)
    disturbance = phadapt.Disturbance("sine", 0.1, 1.0)
    actuator = phadapt.Actuator(jnp.asarray([50.0, 20.0]), disturbance)
    deployment = phadapt.Deployment(200.0, 1, sensor, actuator)
    ts = jnp.linspace(0.0, 1.0, 11)
    options = phadapt.solver_options("batch")
    sampler = phadapt.UniformSampler()
    return (system, law, sampler, jax.random.key(1), ts, options, jnp.asarray(0.01), deployment)


def config_of(args):
    return fingerprint(args, 8, 2, 1, "Vmapped()")


def leaves(obj, path=()):
    """``(path, value)`` of every number, string and array inside `obj`, through every
    field of every dataclass (static or not), dict and sequence."""
    if isinstance(obj, bool | int | float | str | np.ndarray | jax.Array):
        if not (isinstance(obj, jax.Array) and jnp.issubdtype(obj.dtype, jax.dtypes.prng_key)):
            yield path, obj
    elif dataclasses.is_dataclass(obj):
        for field in dataclasses.fields(obj):
            yield from leaves(getattr(obj, field.name), (*path, field.name))
    elif isinstance(obj, dict):
        for key, value in obj.items():
            yield from leaves(value, (*path, key))
    elif isinstance(obj, list | tuple):
        for i, value in enumerate(obj):
            yield from leaves(value, (*path, i))


def replaced(obj, path, value):
    """`obj` with the leaf at `path` replaced, bypassing every constructor (a static
    field is changed as an array is)."""
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(obj, dict | list):
        new = copy.copy(obj)
        new[head] = replaced(obj[head], rest, value)
        return new
    if isinstance(obj, tuple):
        return tuple(replaced(v, rest, value) if i == head else v for i, v in enumerate(obj))
    new = copy.copy(obj)
    object.__setattr__(new, head, replaced(getattr(obj, head), rest, value))
    return new


def other_value(draw, old):
    """A value of `old`'s kind that differs from it (bit for bit)."""
    if isinstance(old, bool):
        return not old
    if isinstance(old, str):
        return draw(st.text(max_size=8).filter(lambda s: s != old))
    if isinstance(old, int):
        return draw(st.integers(-(10**6), 10**6).filter(lambda v: v != old))
    floats = st.floats(allow_nan=True, allow_infinity=True)
    if isinstance(old, float):
        return draw(floats.filter(lambda v: identity(v) != identity(old)))
    a = np.array(old)
    if a.size == 0:
        return np.zeros((1, *a.shape[1:]), a.dtype)
    i = draw(st.integers(0, a.size - 1))
    flat = a.reshape(-1).copy()
    if a.dtype.kind == "f":
        flat[i] = draw(floats.filter(lambda v: identity(v) != identity(flat[i].item())))
    elif a.dtype.kind == "b":
        flat[i] = not flat[i]
    else:
        flat[i] = flat[i] + 1
    return jnp.asarray(flat.reshape(a.shape))


INPUTS = fingerprinted_inputs()
LEAVES = [(i, path) for i, arg in enumerate(INPUTS) for path, _ in leaves(arg)]


def test_equal_inputs_give_equal_fingerprints():
    again = fingerprinted_inputs()
    assert config_of(again) == config_of(INPUTS)
    assert identity_sha256(config_of(again)) == identity_sha256(config_of(INPUTS))
    refuse_other(config_of(INPUTS), config_of(again), "here")  # nothing differs
    # Static fields, Python scalars and strings are there, not only arrays.
    paths = {path for _, path in LEAVES}
    for static in (
        ("adaptation", "sigma"),
        ("stepsize_controller", "rtol"),
        ("sample_rate",),
        ("sensor", "encoder_counts"),
        ("sensor", "velocity"),
        ("actuator", "disturbance", "kind"),
        ("max_steps",),
    ):
        assert static in paths


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_any_change_of_any_field_changes_the_fingerprint(data):
    which, path = data.draw(st.sampled_from(LEAVES))
    old = dict(leaves(INPUTS[which]))[path]
    new = other_value(data.draw, old)
    args = list(INPUTS)
    args[which] = replaced(INPUTS[which], path, new)
    saved, wanted = config_of(INPUTS), config_of(args)
    assert identity_sha256(saved) != identity_sha256(wanted)
    # The refusal names the input and the field.
    from phadapt._batch._checkpoint import INPUTS as NAMES

    with pytest.raises(ValueError, match=f"another {NAMES[which]} \\(") as refused:
        refuse_other(saved, wanted, "here")
    assert not path or isinstance(path[-1], int) or str(path[-1]) in str(refused.value)


def test_functions_are_known_by_name_source_and_closure():
    def make(scale):
        def potential(q, params):
            return scale * jnp.sum(q)

        return potential

    assert identity(make(1.0)) == identity(make(1.0))
    assert identity(make(1.0)) != identity(make(2.0))  # its closure
    system = phadapt.planar_2r()
    other = replaced(system, ("potential",), make(1.0))
    with pytest.raises(ValueError, match="another system \\(potential "):
        refuse_other({"system": identity(system)}, {"system": identity(other)}, "here")
    # The same in another process: no memory address, no id.
    assert "0x" not in str(identity(fingerprinted_inputs()))


# -- cause 1: a resume with other options is refused, naming the option -------------------


def test_a_resume_with_other_options_is_refused_naming_them(paper, tmp_path):
    system, gains, trajectory = paper
    law = phadapt.AdaptivePH(system, trajectory, gains, phadapt.SigmaModification(0.1))
    phadapt.monte_carlo(system, law, 4, checkpoint_dir=tmp_path, **MC)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    sigma = phadapt.AdaptivePH(system, trajectory, gains, phadapt.SigmaModification(0.2))
    for controller, options, message in (
        (law, phadapt.solver_options("batch", rtol=1e-3), "rtol 1e-06 -> 0.001"),
        (law, phadapt.solver_options("batch", atol=1e-6), "atol 1e-08 -> 1e-06"),
        (sigma, None, "another controller \\(adaptation.sigma 0.1 -> 0.2\\)"),
    ):
        with pytest.raises(ValueError, match=message):
            phadapt.monte_carlo(
                system, controller, 4, checkpoint_dir=tmp_path, options=options, **MC
            )
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # nothing lost


# -- cause 2: chunks carry their run's identity and are checked field by field -----------


def forged(path, start, stop, change):
    """Re-seal the chunk at `path` (as anyone can: the seal is a checksum, not a
    signature) as members ``start..stop-1`` with its arrays changed by `change`."""
    metadata, payload = read_sealed(path, "chunk")
    with np.load(io.BytesIO(payload)) as data:
        arrays = change({k: data[k] for k in data.files})
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    target = path.parent / f"chunk-{start:012d}-{stop:012d}.ckpt"
    write_sealed(target, "chunk", {**metadata, "members": [start, stop]}, buffer.getvalue())
    return target


def test_a_chunk_of_another_run_or_shape_is_refused(paper_loop, tmp_path):
    system, law = paper_loop
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    whole = phadapt.monte_carlo(system, law, 6, checkpoint_dir=ours, **MC)
    loose = phadapt.solver_options("batch", rtol=1e-3)  # same key, same shapes
    phadapt.monte_carlo(system, law, 6, checkpoint_dir=theirs, options=loose, **MC)
    first = "chunk-000000000000-000000000002.ckpt"
    last = ours / "chunk-000000000004-000000000006.ckpt"
    middle = ours / "chunk-000000000002-000000000004.ckpt"
    shutil.copy(theirs / first, ours / first)
    with pytest.raises(ValueError, match=f"{first} belongs to another run"):
        phadapt.monte_carlo(system, law, 6, checkpoint_dir=ours, **MC)
    (ours / first).unlink()
    last.unlink()
    for change, field in (
        (lambda a: {k: v[:1] for k, v in a.items()}, "`q0` of shape \\(1, 2\\)"),
        (lambda a: {**a, "qbar_final": a["qbar_final"][:, :1]}, "`qbar_final` of shape"),
        (lambda a: {**a, "status": a["status"].astype(float)}, "`status` .* of a int"),
        (lambda a: {**a, "ise": a["ise"].astype(np.float32)}, "`ise` of dtype float32"),
    ):
        forged(middle, 4, 6, change)
        with pytest.raises(ValueError, match=f"{last.name} holds a field {field}"):
            phadapt.monte_carlo(system, law, 6, checkpoint_dir=ours, **MC)
    last.unlink()
    resumed = phadapt.monte_carlo(system, law, 6, checkpoint_dir=ours, **MC)
    for a, b in zip(
        jax.tree.leaves(resumed.metrics), jax.tree.leaves(whole.metrics), strict=True
    ):
        np.testing.assert_array_equal(a, b)


def test_a_chunk_configuration_that_is_not_an_object_is_refused(tmp_path):
    (tmp_path / "config.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="config.json is not a JSON object"):
        ChunkStore(tmp_path, {"n": 1}, {"k": 2, "m": 4, "t": 3})


def test_the_assembled_results_take_only_whole_chunks(paper_loop):
    """A saved chunk of the wrong size is refused before anything is computed: no
    uninitialised or broadcast row can reach a result."""
    from phadapt._batch._engine import MemberProblem, mesh_of
    from phadapt._sim._batching import Vmapped

    system, law = paper_loop
    problem = MemberProblem(system, law, *INPUTS[2:7], None)
    short = {"x": np.ones(1)}
    with pytest.raises(ValueError, match="members 0..1 has an output of shape \\(1,\\)"):
        run_chunks(
            problem,
            np.arange(4),
            chunk=2,
            mesh=mesh_of(jax.devices()[:1]),
            batching=Vmapped(),
            saved={0: short},
        )


# -- cause 3: the tuning checkpoint knows its closed loop and seals its history ----------


@pytest.mark.slow
def test_tuning_resume_refuses_another_law_and_a_forged_history(paper, tmp_path):
    system, gains, trajectory = paper
    law = phadapt.AdaptivePH(system, trajectory, gains, phadapt.SigmaModification(0.1))
    tune(system, law, steps=2, checkpoint_dir=tmp_path, **TUNE)
    other = phadapt.AdaptivePH(system, trajectory, gains, phadapt.SigmaModification(0.2))
    resume = dict(steps=3, checkpoint_dir=tmp_path, resume=True, **TUNE)
    with pytest.raises(ValueError, match="another closed_loop \\(controller.adaptation.sigma"):
        tune(system, other, **resume)
    with pytest.raises(ValueError, match="another closed_loop \\(system.constants.g"):
        tune(phadapt.vertical_2r(), law, **resume)
    path = checkpoint_path(tmp_path)
    data = path.read_bytes()
    metadata, payload = read_sealed(path, "tuning")
    # One digit edited: the seal; a re-sealed history that is not numbers: its check.
    head, mark, rest = data.partition(b'"loss_history": [')
    i = next(i for i, c in enumerate(rest) if chr(c).isdigit())
    digit = str((int(chr(rest[i])) + 1) % 10).encode()
    path.write_bytes(head + mark + rest[:i] + digit + rest[i + 1 :])
    with pytest.raises(ValueError, match="corrupt"):
        tune(system, law, **resume)
    for bad in (None, True, math.nan, "0.1"):
        history = [bad, *metadata["loss_history"][1:]]
        write_sealed(path, "tuning", {**metadata, "loss_history": history}, payload)
        with pytest.raises(ValueError, match=f"{path} is corrupt"):
            tune(system, law, **resume)


def test_the_tuning_checkpoint_knows_the_whole_deployment_and_options(paper_loop):
    """Two deployments that differ in a sensor's noise print alike (equinox shows arrays
    by shape), so a checkpoint keyed on their repr resumed under another sensor; the
    checkpoint's identity tells them apart, and options that differ where
    `options_identity` does not look (the PID's coefficients)."""
    import diffrax

    from phadapt._tuning._run import prepare_run
    from phadapt._tuning._tune import checkpoint_identity

    system, law = paper_loop
    cost = phadapt.TuningCost(horizon=0.5)

    def meta(**changes):
        problem = phadapt.TuningProblem(train_batch=1, heldout_batch=1, cost=cost, **changes)
        return checkpoint_identity(prepare_run(system, law, problem), system, law)

    quiet, noisy = (
        phadapt.Deployment(100.0, sensor=phadapt.Sensor(q_noise=noise))
        for noise in (1e-4, 1e-3)
    )
    assert repr(quiet) == repr(noisy)
    assert meta(deployment=quiet) == meta(deployment=quiet)
    assert meta(deployment=quiet)["deployment"] != meta(deployment=noisy)["deployment"]
    tuning = phadapt.solver_options("tuning")
    other = dataclasses.replace(
        tuning,
        stepsize_controller=diffrax.PIDController(
            rtol=tuning.stepsize_controller.rtol,
            atol=tuning.stepsize_controller.atol,
            pcoeff=0.3,
            icoeff=0.4,
        ),
    )
    assert meta(options=tuning) != meta(options=other)


# -- the command line: killed at every write, resumed with other options or a foreign chunk -


ARGS = ["--n", "3", "--t1", "1", "--num-save", "11", "--chunk", "2", "--compare-n", "0"]
ARGS += ["--no-progress"]


def chunk_files(out):
    folder = out.with_name(out.name + ".partial")
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("chunk-*.ckpt")}


@pytest.mark.slow
def test_kill_at_every_write_then_resume_refuses_other_options_and_foreign_chunks(
    tmp_path, monkeypatch, capsys
):
    # A chunk of another run (another seed: same shapes, another fingerprint).
    stash = tmp_path / "foreign"
    stash.mkdir()
    real_save = ChunkStore.save

    def keep_a_copy(self, start, metrics):
        real_save(self, start, metrics)
        for chunk in self.dir.glob("chunk-*.ckpt"):
            shutil.copy(chunk, stash / chunk.name)

    monkeypatch.setattr(ChunkStore, "save", keep_a_copy)
    assert main(["montecarlo", "--out", str(tmp_path / "other"), *ARGS, "--seed", "2"]) == 0
    monkeypatch.undo()
    out = tmp_path / "out"
    reference = tmp_path / "reference"
    assert main(["montecarlo", "--out", str(reference), *ARGS]) == 0
    with np.load(reference / "results.npz") as data:
        expected = {k: data[k] for k in data.files}
    k, refused = 1, 0
    while True:
        shutil.rmtree(out.with_name("out.partial"), ignore_errors=True)
        calls = kill_at(monkeypatch, k)
        try:
            code = main(["montecarlo", "--out", str(out), *ARGS])
        except Killed:
            monkeypatch.undo()
            before = chunk_files(out)
            if before:  # the configuration is written: another one is refused
                partial = out.with_name("out.partial")
                disk = {q: q.read_bytes() for q in partial.rglob("*") if q.is_file()}
                assert main(["montecarlo", "--resume", str(out), *ARGS, "--rtol", "1e-3"]) == 2
                err = capsys.readouterr().err
                assert "another solver_options (stepsize_controller.rtol" in err
                assert chunk_files(out) == before  # nothing lost
                # nothing touched: the manifest and the lock are those of the killed run
                assert {q: q.read_bytes() for q in partial.rglob("*") if q.is_file()} == disk
                name = next(iter(before))
                shutil.copy(stash / name.name, out.with_name("out.partial") / name)
                assert main(["montecarlo", "--resume", str(out), *ARGS]) == 2
                assert "belongs to another run" in capsys.readouterr().err
                (out.with_name("out.partial") / name).write_bytes(before[name])
                refused += 1
            assert main(["montecarlo", "--resume", str(out), *ARGS]) == 0
            with np.load(out / "results.npz") as data:
                for key in expected:
                    np.testing.assert_array_equal(data[key], expected[key])
            shutil.rmtree(out)
            k += 1
            continue
        monkeypatch.undo()
        assert code == 0 and calls["n"] == k - 1
        break
    assert refused >= 2  # killed with one and with two chunks saved
