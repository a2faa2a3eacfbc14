"""Before the robot: the parameter-drift study and the trajectory-initialization study of
the paper's Sec. V remark, on the paper's 2R arm."""

import jax
import jax.numpy as jnp
import numpy as np

from .._batch import monte_carlo
from .._controllers import (
    AdaptivePH,
    Projection,
    SigmaModification,
    Sinusoid,
    paper_gains,
    paper_trajectory,
)
from .._sim import Actuator, Deployment, Disturbance, Sensor, simulate
from .._systems import planar_2r

#: Scenarios of the drift study: (reference, noise on q [rad], velocity estimate,
#: disturbance standard deviation [N m]). The slow reference is the classical
#: low-excitation case. (A constant set point does not work for this law on the
#: horizontal arm: with q_d' = q_d'' = 0 and no gravity the regressor (31) is identically
#: zero, so (34) does not adapt at all.)
DRIFT_SCENARIOS = {
    "paper sinusoid, filtered velocity, noise 1e-3, d 0.2": ("paper", 1e-3, "filtered", 0.2),
    "paper sinusoid, raw difference, noise 2e-3, d 0.5": ("paper", 2e-3, "difference", 0.5),
    "slow reference, raw difference, noise 2e-3, d 0.5": ("slow", 2e-3, "difference", 0.5),
}
_REFERENCES = {
    "paper": paper_trajectory,
    "slow": lambda: Sinusoid(amplitude=(0.1, 0.1), frequency=(0.05, 0.05)),
}


def drift_adaptations(system, sigma: float = 0.01) -> dict:
    """The laws compared: (34) as written, projection onto [0.1, 10] x nominal (friction
    >= 0), and sigma-modification."""
    return {
        "plain (34)": None,
        "projection": Projection.relative(system.nominal),
        f"sigma = {sigma}": SigmaModification(sigma),
    }


def drift_study(
    t1: float = 600.0,
    *,
    scenarios: dict | None = None,
    sample_rate: float = 500.0,
    num_save: int = 601,
    sigma: float = 0.01,
    key: jax.Array | None = None,
) -> dict:
    """Parameter drift of the adaptive law (33)-(34) under noise and a disturbance (the
    README's "Parameter drift" table, `format_drift_table`, and figure,
    `phadapt.plot.plot_drift`).

    The paper's 2R arm, starting on its reference (``q(0) = q_d(0)``,
    ``p(0) = M(q_d(0)) q_d'(0)`` with the real parameters, the estimates at the nominal
    values), a sampled controller at `sample_rate` (a `Deployment`) with Gaussian noise on
    q, the velocity from the backward difference (``"filtered"``: through a 5 ms
    first-order filter) and a band-limited noise `Disturbance` torque (cutoff 2 Hz), for
    each scenario and each law of `drift_adaptations`: (34) as written, `Projection`
    onto ``[0.1, 10] x nominal`` and `SigmaModification`. Every run shares one noise key.

    **Arguments:**

    - `t1`: the horizon [s] (default 600).
    - `scenarios`: ``{name: (reference, q_noise [rad], velocity, disturbance std
      [N m])}``, with reference ``"paper"`` (the paper's sinusoid (42)-(43)) or
      ``"slow"`` (``0.1 sin(0.05 t)``) and velocity a `Sensor` velocity (default
      `DRIFT_SCENARIOS`).
    - `sample_rate`: ``f_s`` of the controller [Hz] (default 500).
    - `num_save`: the number of save times on ``[0, t1]`` (default 601; ``t1 f_s /
      (num_save - 1)`` must be an integer).
    - `sigma`: the leakage of the `SigmaModification` law (default 0.01).
    - `key`: the sensor noise and the disturbance, a ``jax.random.key`` (``None``:
      ``jax.random.key(0)``).

    **Returns:** ``{scenario: {law: row}}``; each row a dict with ``"ts"`` (the save
    times), ``"estimate_error"`` (``||theta_hat - theta||`` at them), ``"qbar_norm"``
    (``||qbar||`` [rad]), ``"estimate_error_at"`` (at ``t1/10``, ``t1/2`` and ``t1``),
    ``"estimate_error_max"`` (after ``t1/10``), ``"qbar_rms_last_20pct"`` (RMS of
    ``||qbar||`` over the last 20 % of the horizon) and ``"estimates_final"``.

    **Raises:** `ValueError` for a scenario with an unknown reference, and as `simulate`
    and `Deployment`.
    """
    system = planar_2r()
    gains = paper_gains()
    key = jax.random.key(0) if key is None else key
    out = {}
    for name, (ref, q_noise, velocity, dist) in (scenarios or DRIFT_SCENARIOS).items():
        if ref not in _REFERENCES:
            raise ValueError(
                f"Scenario {name!r}: the reference must be one of {sorted(_REFERENCES)}, "
                f"got {ref!r}."
            )
        deployment = Deployment(
            sample_rate,
            sensor=Sensor(q_noise, velocity=velocity, tau=0.005),
            actuator=Actuator(disturbance=Disturbance("noise", dist, 2.0)),
        )
        trajectory = _REFERENCES[ref]()
        qd, qd1, _ = trajectory.derivatives(0.0)
        p0 = system.mass(qd, system.real) @ qd1
        out[name] = {}
        for law, adaptation in drift_adaptations(system, sigma).items():
            controller = AdaptivePH(system, trajectory, gains, adaptation)
            start = dict(q0=qd, p0=p0, t1=t1, num_save=num_save)
            sol = simulate(system, controller, deployment=deployment, key=key, **start)
            out[name][law] = _drift_row(sol, system, t1)
    return out


def _drift_row(sol, system, t1) -> dict:
    err = np.linalg.norm(np.asarray(sol.estimates) - np.asarray(system.real), axis=1)
    qbar = np.linalg.norm(np.asarray(sol.qbar), axis=1)
    ts = np.asarray(sol.ts)
    last = ts >= 0.8 * t1
    return {
        "ts": ts,
        "estimate_error": err,
        "qbar_norm": qbar,
        "estimate_error_at": {
            f"{t:g}": float(np.interp(t, ts, err)) for t in (t1 / 10, t1 / 2, t1)
        },
        "estimate_error_max": float(np.max(err[ts >= t1 / 10])),
        "qbar_rms_last_20pct": float(np.sqrt(np.mean(qbar[last] ** 2))),
        "estimates_final": np.asarray(sol.estimates[-1]).tolist(),
    }


def format_drift_table(study: dict) -> str:
    """The README table of `drift_study`: one row per scenario and law, the estimate
    error at ``t1/10``, ``t1/2`` and ``t1``, its maximum after ``t1/10`` and the RMS
    tracking error over the last 20 %.

    **Arguments:**

    - `study`: the result of `drift_study`.

    **Returns:** the table as a markdown string.
    """
    some = next(iter(next(iter(study.values())).values()))
    times = list(some["estimate_error_at"])
    head = ["scenario", "law", *(f"‖θ̂−θ‖ at {t} s" for t in times)]
    head += ["max ‖θ̂−θ‖ after T/10", "RMS ‖q̄‖ last 20 %"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for ref, laws in study.items():
        for law, r in laws.items():
            cells = [ref, law, *(f"{r['estimate_error_at'][t]:.3f}" for t in times)]
            cells += [f"{r['estimate_error_max']:.3f}", f"{r['qbar_rms_last_20pct']:.2e}"]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def initialization_study(
    blend_times=(0.5, 1.0, 2.0, 4.0),
    *,
    n: int = 64,
    t1: float = 40.0,
    num_save: int = 401,
    settle_tol: float = 0.01,
    key: jax.Array | None = None,
) -> list[dict]:
    """The paper's Sec. V remark quantified: the Monte Carlo set (`UniformSampler`
    defaults, the paper's 2R arm, gains and law (33)-(34), continuous) without and with
    trajectory initialization (`BlendedTrajectory`, through ``Deployment(blend_time=T)``)
    for each blend time. Errors, ISE and settling are those of the law, against the
    reference it tracks (q_r, equal to q_d after the blend); peak torque over the save
    times; final parameter error ``||theta_hat - theta||``. Medians over the members that
    succeeded (and the 95th percentile of the peak torque). The README's "Trajectory
    initialization" table is `format_initialization_table` of it.

    **Arguments:**

    - `blend_times`: the blend times ``T`` [s] to compare with the paper's law (default
      0.5, 1, 2 and 4 s).
    - `n`: members of the Monte Carlo set (default 64).
    - `t1`: the horizon [s] (default 40).
    - `num_save`: the number of save times on ``[0, t1]`` (default 401).
    - `settle_tol`: the settling tolerance on ``||qbar||`` [rad] (default 0.01).
    - `key`: the Monte Carlo draws, a ``jax.random.key`` (``None``: ``jax.random.key(0)``;
      the same set for every case).

    **Returns:** a list of dicts, one per case (first the paper's, ``"blend_time":
    None``), with ``"blend_time"``, ``"n"``, ``"failures"``, ``"ise_median"``,
    ``"peak_torque_median"``, ``"peak_torque_p95"``, ``"settling_time_median"``,
    ``"not_settled"`` (members that never settle) and
    ``"parameter_error_final_median"``.
    """
    system = planar_2r()
    controller = AdaptivePH(system, paper_trajectory(), paper_gains())
    rows = []
    for blend in (None, *blend_times):
        deployment = None if blend is None else Deployment(blend_time=jnp.asarray(blend))
        grid = dict(t1=t1, num_save=num_save, settle_tol=settle_tol)
        r = monte_carlo(
            system, controller, n, key=key, deployment=deployment, progress=False, **grid
        )
        ok = r.succeeded
        settle = r.settling_time[ok]
        rows.append(
            {
                "blend_time": blend,
                "n": int(r.n),
                "failures": int(np.sum(~ok)),
                "ise_median": float(np.median(r.ise[ok])),
                "peak_torque_median": float(np.median(r.peak_torque[ok])),
                "peak_torque_p95": float(np.percentile(r.peak_torque[ok], 95)),
                "settling_time_median": float(np.median(settle)),
                "not_settled": int(np.sum(~np.isfinite(settle))),
                "parameter_error_final_median": float(
                    np.median(np.linalg.norm(r.parameter_error_final[ok], axis=1))
                ),
            }
        )
    return rows


def format_initialization_table(rows: list[dict]) -> str:
    """The README table of `initialization_study`: one row per case, the median ISE,
    peak torque (median and 95th percentile), median settling time, the number of
    members that never settle and the median final parameter error.

    **Arguments:**

    - `rows`: the result of `initialization_study`.

    **Returns:** the table as a markdown string.
    """
    head = [
        "trajectory initialization",
        "ISE med",
        "peak |u| med",
        "peak |u| p95",
        "settle med [s]",
        "unsettled",
        "‖θ̂−θ‖(T) med",
    ]
    lines = ["| " + " | ".join(h.replace("|", "\\|") for h in head) + " |", "|" + "---|" * 7]
    for r in rows:
        name = "none (paper)" if r["blend_time"] is None else f"blend T = {r['blend_time']:g} s"
        cells = [
            name,
            f"{r['ise_median']:.4f}",
            f"{r['peak_torque_median']:.2f}",
            f"{r['peak_torque_p95']:.2f}",
            f"{r['settling_time_median']:.2f}",
            f"{r['not_settled']:d}",
            f"{r['parameter_error_final_median']:.3f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
