"""The Panda rows of the benchmark runner (``python benchmarks/run.py --only panda``).

The 7-DoF Panda with its 10 payload parameters adapted (law (33)-(34)), members drawn by
`phadapt.robots.PayloadSampler` (0-3 kg, centre of mass within 10 cm, ``qbar(0)`` within
0.05 rad). "1 kHz references" is read as: every method saves (scipy: ``t_eval``) the
solution on a 1 kHz grid, ``1000 t1 + 1`` points; the step size stays adaptive (Tsit5 /
RK45 at rtol 1e-6, atol 1e-8). Rows:

- phadapt per trajectory, `monte_carlo` at N members, first call (with compile) and second;
- scipy ``solve_ivp`` + Pinocchio (`scipy_pinocchio.PinocchioLoop`) per trajectory, on the
  first `scipy_members` of the same members, and its agreement with phadapt at ``t1``;
- one right-hand side per member (phadapt, ``jit(vmap)`` at N) against Pinocchio's C++
  ``crba + rnea`` at one configuration (the minimum of five interleaved rounds each).
"""

import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy_pinocchio

import phadapt


def bench_panda(n=256, t1=40.0, scipy_members=2, save_hz=1000.0):
    start = time.perf_counter()
    case = phadapt.case("panda")
    build_s = time.perf_counter() - start
    system = case.system
    controller = phadapt.AdaptivePH(system, case.trajectory, case.gains)
    sampler = phadapt.robots.PayloadSampler()
    num_save = int(round(save_hz * t1)) + 1
    kwargs = dict(sampler=sampler, t1=t1, num_save=num_save, progress=False, chunk=n)
    kwargs["trajectories"] = range(scipy_members)
    walls = []
    for _ in range(2):
        start = time.perf_counter()
        result = phadapt.monte_carlo(system, controller, n, **kwargs)
        walls.append(time.perf_counter() - start)
    ts = np.asarray(result.ts)
    scipy_times, errors = [], []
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
        mine = np.asarray(result.trajectories.q[i, -1])
        errors.append(float(np.max(np.abs(sol.y[:7, -1] - mine))))
    # One right-hand side per member at N, against crba + rnea.
    from phadapt._sim import initial_state
    from phadapt._sim._closed_loop import vector_field

    x0 = initial_state(system, controller, case.trajectory(0.0) + 0.01, None, None)
    xs = jnp.tile(x0[None], (n, 1)) + 1e-3 * jax.random.normal(
        jax.random.PRNGKey(0), (n, x0.size)
    )
    field = jax.jit(jax.vmap(lambda x: vector_field(0.3, x, (system, controller))))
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
    scipy_s = float(np.mean(scipy_times))
    steady = walls[1] / n
    return {
        "n": n,
        "t1": t1,
        "num_save": num_save,
        "build_s": build_s,
        "phadapt_first_call_s": walls[0],
        "phadapt_second_call_s": walls[1],
        "phadapt_per_trajectory_s": steady,
        "median_steps": float(np.median(np.asarray(result.metrics.num_steps))),
        "scipy_pinocchio_per_trajectory_s": scipy_s,
        "scipy_pinocchio_members": scipy_members,
        "speedup_vs_scipy_pinocchio": scipy_s / steady,
        "max_final_q_difference_rad": max(errors),
        "rhs_per_member_us": rhs_us,
        "pinocchio_crba_rnea_us": pin_us,
        "rhs_ratio_vs_pinocchio": rhs_us / pin_us,
        "load_average": list(__import__("os").getloadavg()),
    }
