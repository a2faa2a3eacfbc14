"""The Panda rows of the benchmark runner (``python benchmarks/run.py --only panda``).

The 7-DoF Panda with its 10 payload parameters adapted (law (33)-(34)), members drawn by
`phadapt.robots.PayloadSampler` (0-3 kg, centre of mass within 10 cm, ``qbar(0)`` within
0.05 rad), the step size adaptive (Tsit5 / RK45 at rtol 1e-6, atol 1e-8). Each save grid
(`SAVE_GRIDS`) is timed on its own: "1 kHz references" read as every method saving (scipy:
``t_eval``) on a 1 kHz grid, ``1000 t1 + 1`` points, and `monte_carlo`'s default grid of
401 points. Rows per grid:

- phadapt per trajectory, `monte_carlo` at N members, first call (with compile) and second;
  phadapt's members carry their input, H (36), its rate and ``lambda_min`` at every saved
  point (the Monte Carlo's torque percentiles and certificate come from them);
- scipy ``solve_ivp`` + Pinocchio (`scipy_pinocchio.PinocchioLoop`) per trajectory, on the
  first `scipy_members` of the same members, and its agreement with phadapt at ``t1``;
  apart from it, the same loop's input (33) at every saved point
  (`PinocchioLoop.inputs`), what its torque percentiles would need.

And once: one right-hand side per member (phadapt, ``jit(vmap)`` at N) against
Pinocchio's C++ ``crba + rnea`` at one configuration (the minimum of five interleaved
rounds each).
"""

import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy_pinocchio

import phadapt

#: Save grids timed, as saved points per second of simulated time (None: `monte_carlo`'s
#: default of 401 points over the horizon).
SAVE_GRIDS = (1000.0, None)


def _grid_row(system, controller, case, n, t1, scipy_members, save_hz):
    num_save = 401 if save_hz is None else int(round(save_hz * t1)) + 1
    kwargs = dict(sampler=phadapt.robots.PayloadSampler(), t1=t1, num_save=num_save)
    kwargs.update(progress=False, chunk=n, trajectories=range(scipy_members))
    walls = []
    for _ in range(2):
        start = time.perf_counter()
        result = phadapt.monte_carlo(system, controller, n, **kwargs)
        walls.append(time.perf_counter() - start)
    ts = np.asarray(result.ts)
    scipy_times, input_times, errors = [], [], []
    for i in range(scipy_members):
        loop = scipy_pinocchio.PinocchioLoop(
            np.asarray(result.params_real[i]),
            *(
                np.asarray(getattr(case.trajectory, f))
                for f in ("offset", "amplitude", "frequency")
            ),
            *(np.diag(np.asarray(g)) for g in (case.gains.kp, case.gains.kd, case.gains.ka)),
            nominal=np.asarray(system.nominal),
        )
        x0 = np.concatenate([result.q0[i], result.p0[i], np.zeros(10)])
        start = time.perf_counter()
        sol = loop.solve(x0, ts)
        scipy_times.append(time.perf_counter() - start)
        start = time.perf_counter()
        loop.inputs(sol.t, sol.y)
        input_times.append(time.perf_counter() - start)
        mine = np.asarray(result.trajectories.q[i, -1])
        errors.append(float(np.max(np.abs(sol.y[:7, -1] - mine))))
    steady = walls[1] / n
    scipy_s, inputs_s = float(np.mean(scipy_times)), float(np.mean(input_times))
    return {
        "num_save": num_save,
        "phadapt_first_call_s": walls[0],
        "phadapt_second_call_s": walls[1],
        "phadapt_per_trajectory_s": steady,
        "median_steps": float(np.median(np.asarray(result.metrics.num_steps))),
        "scipy_pinocchio_per_trajectory_s": scipy_s,
        "scipy_pinocchio_members": scipy_members,
        "speedup_vs_scipy_pinocchio": scipy_s / steady,
        "scipy_inputs_per_trajectory_s": inputs_s,
        "speedup_vs_scipy_pinocchio_with_inputs": (scipy_s + inputs_s) / steady,
        "max_final_q_difference_rad": max(errors),
    }


def bench_panda(n=256, t1=40.0, scipy_members=2, save_grids=SAVE_GRIDS):
    start = time.perf_counter()
    case = phadapt.case("panda")
    build_s = time.perf_counter() - start
    system = case.system
    controller = phadapt.AdaptivePH(system, case.trajectory, case.gains)
    grids = [_grid_row(system, controller, case, n, t1, scipy_members, hz) for hz in save_grids]
    # One right-hand side per member at N, against crba + rnea.
    x0 = phadapt.initial_state(system, controller, case.trajectory(0.0) + 0.01, None, None)
    xs = jnp.tile(x0[None], (n, 1)) + 1e-3 * jax.random.normal(
        jax.random.PRNGKey(0), (n, x0.size)
    )
    field = jax.jit(jax.vmap(lambda x: phadapt.vector_field(0.3, x, (system, controller))))
    jax.block_until_ready(field(xs))
    # Interleaved rounds, the minimum of each side: both are short and the machine is
    # shared, so one pass of either moves by up to ~1.5x.
    rhs_rounds, pin_rounds = [], []
    for _ in range(5):
        start, repeats = time.perf_counter(), 20
        for _ in range(repeats):
            out = field(xs)
        jax.block_until_ready(out)
        rhs_rounds.append((time.perf_counter() - start) / repeats / n * 1e6)
        pin_rounds.append(scipy_pinocchio.rnea_crba_time() * 1e6)
    rhs_us, pin_us = min(rhs_rounds), min(pin_rounds)
    return {
        "n": n,
        "t1": t1,
        "build_s": build_s,
        "grids": grids,
        "rhs_per_member_us": rhs_us,
        "pinocchio_crba_rnea_us": pin_us,
        "rhs_ratio_vs_pinocchio": rhs_us / pin_us,
        "load_average": list(os.getloadavg()),
    }
