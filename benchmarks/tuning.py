"""Gradient tuning, measured: ``python benchmarks/tuning.py`` (``--quick`` for a smoke
run at tiny sizes, ``--only gradient|baselines|study``).

- gradient: the forward cost against its gradient, forward mode (one tangent per tuned
  number) and reverse mode (through the solve), first call (compile included) and
  steady state, on the paper's 2R case and on the Panda with the arm cost;
- baselines: Adam through the solve against Nelder-Mead and CMA-ES on the same
  parameters, the same training batch and the same wall time (Adam's, its compile
  included), held-out J of each;
- study: the Panda, PH law (33)-(34) and Slotine-Li, catalog gains against tuned gains,
  evaluated on held-out payloads under a deployment (1 kHz, 16-bit encoder, filtered
  difference velocity, the published torque limits); and the PH law's blind spot on a
  static reference (a constant gravity error is an equilibrium of (33)-(34)).

Writes ``benchmarks/tuning_results.json`` (atomically) and prints the tables.
"""

# ruff: noqa: E402
import argparse
import json
import os
import pathlib
import resource
import sys
import time

import diffrax
import jax
import numpy as np

import phadapt

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import write_json

#: What ``phadapt tune`` does for a robot arm where its command line leaves things out
#: (its ``--help``): the sizes and the learning rate, the payload mass range relative to
#: the case's payload, and the effort weight (tests/test_benchmarks.py checks that they
#: are still the command's); and the solves' tolerances, its ``TOLERANCES["robot"]``.
ROBOT_TUNE_DEFAULTS = {"steps": 40, "batch": 8, "heldout": 32, "t1": 5.0, "lr": 0.1}
PAYLOAD_RANGE = (0.25, 1.75)
ROBOT_CONTROL_WEIGHT = 0.1
ROBOT_RTOL, ROBOT_ATOL = 1e-6, 1e-8


def start_parameters(system, controller, parameterization):
    """The controller's gains as `phadapt.tune` starts from them: per-joint natural
    frequencies about the desired motion's start (``"natural"``), else the positive
    log-diagonals or Cholesky factors (`phadapt.PositiveGains`)."""
    if parameterization == "natural":
        q0 = controller.trajectory.derivatives(0.0)[0]
        return phadapt.NaturalFrequencyGains.from_gains(controller.gains, system, q0)
    return phadapt.PositiveGains.from_gains(controller.gains, parameterization)


def _env() -> dict:
    return {
        "jax": jax.__version__,
        "devices": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "loadavg_at_start": os.getloadavg(),
    }


def _timed(fn):
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    return time.perf_counter() - start, out


def _first_and_steady(fn, repeats=3):
    first, _ = _timed(fn)
    steady = min(_timed(fn)[0] for _ in range(repeats))
    return {"first_s": first, "steady_s": steady}


def paper_setup(quick):
    case = phadapt.case("planar_2r")
    controller = phadapt.AdaptivePH(case.system, case.trajectory, case.gains)
    cost = phadapt.TuningCost(horizon=5.0 if quick else 20.0)
    batch, heldout = (8, 16) if quick else (64, 256)
    options = phadapt.solver_options("tuning")
    return case, controller, cost, batch, heldout, "log", 0.05, options


def panda_setup(quick, law=phadapt.AdaptivePH):
    """The Panda as ``phadapt tune --system panda`` tunes it (cli/_tune.py)."""
    case = phadapt.case("panda:2" if quick else "panda")
    controller = law(case.system, case.trajectory, case.gains)
    mass = 1.5
    sampler = phadapt.robots.PayloadSampler(
        mass_range=tuple(f * mass for f in PAYLOAD_RANGE), com_offset=0.05, q0_spread=0.05
    )
    defaults = ROBOT_TUNE_DEFAULTS
    cost = phadapt.TuningCost(
        horizon=1.0 if quick else defaults["t1"],
        sampler=sampler,
        torque_limits=tuple(case.torque_limits),
        control_weight=ROBOT_CONTROL_WEIGHT,
    )
    options = phadapt.solver_options("tuning", rtol=ROBOT_RTOL, atol=ROBOT_ATOL)
    batch, heldout = (2, 4) if quick else (defaults["batch"], defaults["heldout"])
    return case, controller, cost, batch, heldout, "natural", defaults["lr"], options


def gradient_rows(setup, reverse=True):
    case, controller, cost, batch, _, parameterization, _, options = setup
    system = case.system
    members = phadapt.sample_members(system, controller, cost, batch, jax.random.key(1))
    params = start_parameters(system, controller, parameterization)
    count = int(jax.flatten_util.ravel_pytree(params)[0].shape[0])
    row = {"case": case.name, "batch": batch, "T": cost.horizon, "tuned_numbers": count}
    row["forward"] = _first_and_steady(
        lambda: phadapt.batch_cost(params, system, controller, members, cost, options=options)
    )
    modes = {"forward_mode": diffrax.ForwardMode()}
    if reverse:
        modes["reverse_mode"] = diffrax.RecursiveCheckpointAdjoint()
    for name, adjoint in modes.items():
        row[name] = _first_and_steady(
            lambda a=adjoint: phadapt.batch_cost_and_grad(
                params, system, controller, members, cost, options=options, adjoint=a
            )
        )
        row[name]["ratio"] = row[name]["steady_s"] / row["forward"]["steady_s"]
    row["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return row


def baseline_rows(setup, steps, seed=0):
    """Adam, Nelder-Mead and CMA-ES at Adam's wall time, on the same members."""
    case, controller, cost, batch, heldout, parameterization, lr, options = setup
    system = case.system
    problem = phadapt.TuningProblem(
        cost=cost,
        train_batch=batch,
        heldout_batch=heldout,
        key=jax.random.key(seed),
        options=options,
        parameterization=parameterization,
    )
    result = phadapt.tune(
        system, controller, problem=problem, steps=steps, learning_rate=lr, progress=False
    )
    rows = {
        "case": case.name,
        "steps": steps,
        "batch": batch,
        "heldout_batch": heldout,
        "initial": result.heldout["initial"],
        "adam": {"wall_s": result.wall_time_s, "heldout": result.heldout["final"]},
    }
    for name, search in (
        ("nelder_mead", phadapt.nelder_mead_tune),
        ("cma_es", phadapt.cma_es_tune),
    ):
        found = search(
            system,
            controller,
            problem=problem,
            max_evals=10**6,
            max_seconds=result.wall_time_s,
        )
        rows[name] = {
            "wall_s": found.evaluations[-1][1],
            "evaluations": len(found.evaluations),
            "heldout": found.heldout["final"],
        }
    for name in ("adam", "nelder_mead", "cma_es"):
        j = rows[name]["heldout"]
        rows[name]["change_pct"] = None if j is None else 100 * (j / rows["initial"] - 1)
    return rows, result


def deployment_of(case):
    return phadapt.Deployment(
        sample_rate=1000.0,
        sensor=phadapt.Sensor(encoder_counts=2**16, velocity="filtered", tau=0.005),
        actuator=phadapt.Actuator(torque_limit=case.torque_limits),
    )


def evaluate_deployed(case, controller, members, t1, seed=0):
    """Each held-out member under the deployment for `t1` s: RMS tracking error, the
    payload mass estimate at `t1` against the real one, peak torque / limit, saturation."""
    system, deployment = case.system, deployment_of(case)
    key = jax.random.key(seed)
    index = list(system.parameter_names).index("payload.m")
    rows = []
    for i in range(members.size):
        plant = system.with_real(members.theta[i])
        k = system.dof
        sol = phadapt.simulate(
            plant,
            controller,
            q0=members.x0[i][:k],
            p0=members.x0[i][k : 2 * k],
            t1=t1,
            num_save=int(t1 * 100) + 1,
            deployment=deployment,
            key=jax.random.fold_in(key, i),
        )
        err = np.linalg.norm(np.asarray(sol.qbar), axis=1)
        rows.append(
            (
                np.sqrt(np.trapezoid(err**2, np.asarray(sol.ts)) / t1),
                float(sol.estimates[-1, index]),
                float(members.theta[i][index]),
                float(np.max(np.abs(np.asarray(sol.u)) / case.torque_limits)),
                float(np.mean(np.asarray(sol.saturation_fraction))),
            )
        )
    rms, estimate, real, peak, saturation = (np.asarray(c) for c in zip(*rows, strict=True))
    return {
        "rms_qbar_rad": float(np.mean(rms)),
        "payload_estimate_abs_error_kg": float(np.mean(np.abs(estimate - real))),
        "payload_estimate_mean_kg": float(np.mean(estimate)),
        "payload_real_mean_kg": float(np.mean(real)),
        "peak_torque_ratio": float(np.max(peak)),
        "saturation_pct": 100 * float(np.mean(saturation)),
    }


def static_reference(case, t1):
    """The PH law against Slotine-Li on a static reference with a 1.5 kg payload the
    controller does not know: the mass estimate and |qbar| at t1."""
    home = np.asarray(case.trajectory(0.0))
    still = phadapt.Sinusoid(
        amplitude=np.zeros_like(home), frequency=np.ones_like(home), offset=home
    )
    out = {}
    index = list(case.system.parameter_names).index("payload.m")
    for name, law in (("ph_adaptive", phadapt.AdaptivePH), ("slotine_li", phadapt.SlotineLi)):
        controller = law(case.system, still, case.gains)
        sol = phadapt.simulate(case.system, controller, q0=home, t1=t1, num_save=201)
        out[name] = {
            "payload_estimate_kg": float(sol.estimates[-1, index]),
            "payload_real_kg": float(case.system.real[index]),
            "qbar_norm_final_rad": float(np.linalg.norm(np.asarray(sol.qbar[-1]))),
        }
    return out


def study(quick, ph_result, steps):
    """Law x {catalog, tuned} on the Panda under the deployment."""
    t_eval = 2.0 if quick else 10.0
    out = {"t_eval": t_eval}
    for name, law in (("ph_adaptive", phadapt.AdaptivePH), ("slotine_li", phadapt.SlotineLi)):
        setup = panda_setup(quick, law)
        case, controller, cost, batch, heldout, parameterization, lr, options = setup
        if name == "ph_adaptive" and ph_result is not None:
            result = ph_result
        else:
            result = phadapt.tune(
                case.system,
                controller,
                problem=phadapt.TuningProblem(
                    cost=cost,
                    train_batch=batch,
                    heldout_batch=heldout,
                    options=options,
                    parameterization=parameterization,
                ),
                steps=steps,
                learning_rate=lr,
                progress=False,
            )
        held = phadapt.sample_members(
            case.system, controller, cost, 4 if quick else 16, jax.random.key(99)
        )
        tuned = phadapt.Gains.diagonal(**result.final_gains)
        out[name] = {
            "catalog": evaluate_deployed(case, controller, held, t_eval),
            "tuned": evaluate_deployed(
                case, law(case.system, case.trajectory, tuned), held, t_eval
            ),
            "tuned_gains": result.tuned,
            "tune_heldout": result.heldout,
            "tune_wall_s": result.wall_time_s,
        }
    out["static_reference"] = static_reference(panda_setup(quick)[0], 5.0 if quick else 20.0)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--only", choices=("gradient", "baselines", "study"))
    parser.add_argument("--out", default=str(HERE / "tuning_results.json"))
    args = parser.parse_args(argv)
    quick, only = args.quick, args.only
    results = {"env": _env(), "quick": quick}
    print(f"jax {jax.__version__}, {jax.device_count()} devices, load {os.getloadavg()[0]:.1f}")
    steps_2r, steps_panda = (5, 3) if quick else (200, 40)
    if only in (None, "gradient"):
        results["gradient"] = [gradient_rows(paper_setup(quick))]
        # Reverse mode on the Panda compiles for minutes (the reason forward mode exists).
        results["gradient"].append(gradient_rows(panda_setup(quick), reverse=quick))
        print(json.dumps(results["gradient"], indent=1))
    ph_result = None
    if only in (None, "baselines"):
        paper_rows, _ = baseline_rows(paper_setup(quick), steps_2r)
        panda_rows, ph_result = baseline_rows(panda_setup(quick), steps_panda)
        results["baselines"] = [paper_rows, panda_rows]
        print(json.dumps(results["baselines"], indent=1))
    if only in (None, "study"):
        results["study"] = study(quick, ph_result, steps_panda)
        print(json.dumps(results["study"], indent=1))
    write_json(pathlib.Path(args.out), results, strict=True)
    return results


if __name__ == "__main__":
    main()
