"""A/B timing of phadapt's vmapped closed loop at two git revisions, side by side.

Each revision's ``phadapt/`` is exported with ``git archive`` (read-only on the repo)
into a temporary folder; the two are then timed in alternating subprocesses, and the
minimum over repeats is kept, so the ratio is robust to the noise of a shared machine::

    python benchmarks/ab_compare.py --base HEAD~1 --head WORKTREE --n 1024 --repeats 3

``WORKTREE`` means the working tree as it is. Used to measure every optimisation
recorded in benchmarks/README.md.
"""

import argparse
import json
import pathlib
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]

WORKLOAD = r"""
import json, sys, time
import numpy as np, jax, jax.numpy as jnp, equinox as eqx, diffrax
import phadapt
n, mode, value, num_save, t1, grad = sys.argv[1:7]
n, value, num_save, t1, grad = int(n), float(value), int(num_save), float(t1), grad == "1"
system, gains, traj = phadapt.planar_2r(), phadapt.paper_gains(), phadapt.paper_trajectory()
ctrl = phadapt.AdaptivePH(system, traj, gains)
q0 = jnp.asarray(np.random.default_rng(0).uniform(-0.5, 0.5, size=(n, 2)))
x0 = jax.vmap(lambda q: phadapt.initial_state(system, ctrl, q0=q))(q0)
ts = jnp.linspace(0.0, t1, num_save)
if mode == "fixed":
    options = phadapt.solver_options("batch", fixed_step=value, max_steps=20000)
else:
    options = phadapt.solver_options("batch", rtol=value, atol=value * 1e-2, max_steps=20000)
def cost(kp, x0):
    c = eqx.tree_at(lambda c: c.gains.kp, ctrl, kp)
    sol = jax.vmap(lambda x: phadapt.solve(system, c, x, ts, options=options))(x0)
    return jnp.mean(sol.ise[:, -1]), sol
f = eqx.filter_jit(lambda kp, x0: jax.grad(lambda k: cost(k, x0)[0])(kp) if grad else cost(kp, x0))
start = time.perf_counter(); out = jax.block_until_ready(f(gains.kp, x0)); first = time.perf_counter() - start
start = time.perf_counter(); out = jax.block_until_ready(f(gains.kp, x0)); steady = time.perf_counter() - start
res = {"first_s": first, "steady_s": steady}
if not grad:
    res["steps"] = int(jnp.max(out[1].num_steps))
    res["final"] = np.asarray(jnp.concatenate([out[1].q[:, -1], out[1].p[:, -1], out[1].zhat[:, -1]], 1))[:4].tolist()
print("RESULT" + json.dumps(res))
"""


def export(rev: str, into: pathlib.Path) -> pathlib.Path:
    if rev == "WORKTREE":
        return ROOT
    into.mkdir(parents=True)
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", rev, "phadapt"], check=True, capture_output=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def run_once(src: pathlib.Path, args) -> dict:
    env_cmd = [sys.executable, "-c", WORKLOAD, str(args.n), args.mode, str(args.value)]
    env_cmd += [str(args.num_save), str(args.t1), "1" if args.grad else "0"]
    out = subprocess.run(
        env_cmd,
        check=True,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(src), "PATH": "/usr/bin:/bin", "EQX_ON_ERROR": "nan"},
        cwd=tempfile.gettempdir(),
    ).stdout
    return json.loads(out.split("RESULT", 1)[1])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", default="HEAD")
    parser.add_argument("--head", default="WORKTREE")
    parser.add_argument("--n", type=int, default=1024)
    parser.add_argument("--mode", choices=["fixed", "pid"], default="fixed")
    parser.add_argument("--value", type=float, default=0.05, help="step (fixed) or rtol (pid)")
    parser.add_argument("--num-save", type=int, default=41)
    parser.add_argument("--t1", type=float, default=40.0)
    parser.add_argument("--grad", action="store_true", help="time the gradient in Kp")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        srcs = {
            r: export(r, pathlib.Path(tmp) / str(i))
            for i, r in enumerate([args.base, args.head])
        }
        results = {r: [] for r in srcs}
        for _ in range(args.repeats):
            for rev, src in srcs.items():
                results[rev].append(run_once(src, args))
    summary = {}
    for rev, runs in results.items():
        best = min(r["steady_s"] for r in runs)
        summary[rev] = {
            "steady_s_min": best,
            "per_trajectory_us": best / args.n * 1e6,
            "first_s_min": min(r["first_s"] for r in runs),
            "steps": runs[0].get("steps"),
            "final": runs[0].get("final"),
        }
    base, head = (summary[r]["steady_s_min"] for r in (args.base, args.head))
    summary["speedup"] = base / head
    print(json.dumps({"config": vars(args), **summary}, indent=1))


if __name__ == "__main__":
    main()
