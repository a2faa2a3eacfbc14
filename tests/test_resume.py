"""Interrupted runs resume to the numbers of an uninterrupted one: the tuning checkpoint
and the Monte Carlo chunks, killed, stopped between chunks or damaged."""

import jax
import numpy as np
import pytest
from helpers import TUNE, Killed, kill_at

import phadapt
from phadapt._batch._checkpoint import ChunkStore
from phadapt._tuning import tune
from phadapt._tuning._checkpoint import checkpoint_path


def leaves_equal(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.slow
def test_checkpoint_kill_and_corruption(paper_loop, tmp_path, monkeypatch):
    system, controller = paper_loop
    full = tune(system, controller, steps=3, checkpoint_dir=tmp_path / "full", **TUNE)
    assert sorted(p.name for p in (tmp_path / "full").iterdir()) == ["checkpoint.eqx"]
    # Killed while writing the step-2 checkpoint: the step-1 one is intact and resumes.
    split = tmp_path / "split"
    kill_at(monkeypatch, 2)
    with pytest.raises(Killed):
        tune(system, controller, steps=3, checkpoint_dir=split, **TUNE)
    monkeypatch.undo()
    assert [p.name for p in split.iterdir()] == ["checkpoint.eqx"]  # no temporary left
    resumed = tune(system, controller, steps=3, checkpoint_dir=split, resume=True, **TUNE)
    assert resumed.loss_history == full.loss_history
    leaves_equal(resumed.params, full.params)
    # Fewer steps than the checkpoint is refused; more continues the run.
    with pytest.raises(ValueError, match="at step 3 and this run asks for steps=2"):
        tune(system, controller, steps=2, checkpoint_dir=split, resume=True, **TUNE)
    # A corrupt or truncated checkpoint names the file.
    path = checkpoint_path(split)
    data = path.read_bytes()
    for damaged in (data[:-3], data.replace(b'"step": 3', b'"step": 2'), b"garbage"):
        path.write_bytes(damaged)
        with pytest.raises(ValueError, match=str(path)):
            tune(system, controller, steps=3, checkpoint_dir=split, resume=True, **TUNE)


MC = dict(key=jax.random.key(3), t1=2.0, num_save=11, progress=False)


def test_monte_carlo_resumes_bitwise(paper_loop, tmp_path, monkeypatch):
    system, controller = paper_loop
    whole = phadapt.monte_carlo(system, controller, 5, chunk=2, **MC)
    chunks = tmp_path / "chunks"
    saves = {"n": 0}
    real_save = ChunkStore.save

    def kill_after_first(self, start, metrics):
        saves["n"] += 1
        if saves["n"] == 2:
            raise Killed
        real_save(self, start, metrics)

    monkeypatch.setattr(ChunkStore, "save", kill_after_first)
    with pytest.raises(Killed):
        phadapt.monte_carlo(system, controller, 5, chunk=2, checkpoint_dir=chunks, **MC)
    monkeypatch.undo()
    assert len(list(chunks.glob("chunk-*.ckpt"))) == 1
    resumed = phadapt.monte_carlo(system, controller, 5, chunk=2, checkpoint_dir=chunks, **MC)
    leaves_equal(resumed.metrics, whole.metrics)
    assert len(list(chunks.glob("chunk-*.ckpt"))) == 3
    # Another configuration is refused, naming what differs; a damaged chunk names its file.
    with pytest.raises(ValueError, match="another chunk"):
        phadapt.monte_carlo(system, controller, 5, chunk=3, checkpoint_dir=chunks, **MC)
    with pytest.raises(ValueError, match="another key \\(\\[0, 3\\] -> \\[0, 4\\]\\)"):
        phadapt.monte_carlo(
            system,
            controller,
            5,
            chunk=2,
            checkpoint_dir=chunks,
            **{**MC, "key": jax.random.key(4)},
        )
    last = sorted(chunks.glob("chunk-*.ckpt"))[-1]
    last.write_bytes(b"PK broken")
    with pytest.raises(ValueError, match=last.name):
        phadapt.monte_carlo(system, controller, 5, chunk=2, checkpoint_dir=chunks, **MC)
    # Another chunk size agrees to rounding (the documented guarantee).
    other = phadapt.monte_carlo(system, controller, 5, chunk=5, **MC)
    np.testing.assert_array_equal(other.status, whole.status)
    for name in ("qbar_final", "estimates_final", "ise", "settling_time"):
        np.testing.assert_allclose(getattr(other, name), getattr(whole, name), rtol=1e-9)


def test_a_batch_in_a_thread_stops_between_chunks(paper_loop, tmp_path, monkeypatch):
    """`monte_carlo(stop=event)`: a Monte Carlo in a thread whose event is set (here once its first
    chunk is on the host) raises `Stopped` before its next chunk; the finished chunk is
    checkpointed and a later run resumes from it, equal to an uninterrupted run."""
    import threading

    import phadapt._batch._engine as engine

    system, law = paper_loop
    kwargs = dict(t1=0.5, num_save=3, chunk=2, progress=False)
    reference = phadapt.monte_carlo(system, law, 6, **kwargs)
    event, outcome = threading.Event(), {}
    host_part = engine._host_part

    def first_then_stop(*args):
        event.set()
        return host_part(*args)

    monkeypatch.setattr(engine, "_host_part", first_then_stop)

    def run():
        try:
            phadapt.monte_carlo(system, law, 6, checkpoint_dir=tmp_path, stop=event, **kwargs)
        except engine.Stopped as error:
            outcome["error"] = error

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    monkeypatch.undo()
    assert isinstance(outcome.get("error"), engine.Stopped)
    saved = [p for p in tmp_path.rglob("*") if p.is_file() and p.suffix == ".ckpt"]
    assert len(saved) == 1
    resumed = phadapt.monte_carlo(system, law, 6, checkpoint_dir=tmp_path, **kwargs)
    np.testing.assert_array_equal(resumed.ise, reference.ise)
