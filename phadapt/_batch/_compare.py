"""Controllers side by side on one shared Monte Carlo set, with matched gains.

Every controller gets the same `Gains` (Kp, Kd, Ka), read as gains of matched stiffness
and damping: the PH laws use them as written; Slotine-Li as ``K = Kd``,
``Lambda = Kd^{-1} Kp``, ``Gamma = Ka`` (so ``K s = Kd ybar + Kp qbar``); computed torque
and PD+ feed back ``-Kp qbar - Kd ybar`` in torque units. Each controller is one
`monte_carlo` run with the same key and sampler: member ``i`` is drawn from
``jax.random.fold_in(key, i)`` (the sampler sees the controller only through its desired
trajectory, which all of them share), so the set is the one ``phadapt.monte_carlo`` draws
for the same key and sampler.
"""

import pathlib
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import numpy as np

from .._controllers import (
    AbstractAdaptation,
    AbstractAdaptiveLaw,
    AbstractController,
    AbstractTrajectory,
    AdaptivePH,
    ComputedTorque,
    Gains,
    NominalTracking,
    PDPlusFeedforward,
    PlainAdaptation,
    SlotineLi,
    paper_gains,
    paper_trajectory,
)
from .._io import write_json, write_text
from .._sim import Deployment, SolverOptions, Status
from .._systems import MechanicalSystem, planar_2r
from ._checkpoint import key_json
from ._montecarlo import monte_carlo
from ._result import MonteCarloResult

#: Controller name -> class, in table order.
CONTROLLERS = {
    "nominal": NominalTracking,
    "ph_adaptive": AdaptivePH,
    "slotine_li": SlotineLi,
    "computed_torque": ComputedTorque,
    "pd_plus": PDPlusFeedforward,
}
#: What a table row calls each controller.
LABELS = {
    "nominal": "nominal (30), no adaptation",
    "ph_adaptive": "PH adaptive (33)-(34)",
    "slotine_li": "Slotine-Li adaptive",
    "computed_torque": "computed torque (nominal)",
    "pd_plus": "PD+ feedforward (nominal)",
}


#: The per-member fields of `Comparison.metrics` (norms where the Monte Carlo keeps vectors).
COMPARISON_FIELDS = (
    "status",
    "ise",
    "peak_torque",
    "settling_time",
    "qbar_final_norm",
    "parameter_error_initial",
    "parameter_error_final",
    "lyapunov_max_increase",
    "saturation_fraction_max",
    "estimate_error_max",
    "qbar_norm",
)


def _comparison_metrics(result: MonteCarloResult, nominal) -> dict:
    """`COMPARISON_FIELDS` of one controller's run: ``parameter_error_*`` are the norms
    ``||theta_hat - theta_real||`` at ``t = 0`` (the nominal model) and at the end."""
    return {
        "status": result.status,
        "ise": result.ise,
        "peak_torque": result.peak_torque,
        "settling_time": result.settling_time,
        "qbar_final_norm": result.qbar_final_norm,
        "parameter_error_initial": np.linalg.norm(
            np.asarray(nominal) - result.params_real, axis=1
        ),
        "parameter_error_final": np.linalg.norm(result.parameter_error_final, axis=1),
        "lyapunov_max_increase": result.lyapunov_max_increase,
        "saturation_fraction_max": np.max(result.saturation_fraction, axis=1),
        "estimate_error_max": result.estimate_error_max,
        "qbar_norm": result.qbar_norm,
    }


class Comparison(eqx.Module):
    """Results of `compare`: per controller and member, the comparison metrics;
    `rows()` gives one summary row per controller (`format_table`).

    **Fields:**

    - `metrics`: ``metrics[name][field]``, one array per member.
    - `ts`: the save times.
    - `q0`, `p0`, `params_real`: the shared inputs of every member.
    - `names`: the controllers, in order.
    - `settle_tol`: the settling tolerance [rad].
    - `info`: configuration and timings.
    """

    metrics: dict
    ts: np.ndarray
    q0: np.ndarray
    p0: np.ndarray
    params_real: np.ndarray
    names: tuple[str, ...] = eqx.field(static=True)
    settle_tol: float = eqx.field(static=True)
    info: dict = eqx.field(static=True)

    def rows(self) -> list[dict]:
        """One summary row per controller (statistics over its successful members)."""
        return [_row(name, self.metrics[name]) for name in self.names]


def _median(x):
    return float(np.median(x)) if x.size else float("nan")


def _row(name: str, m: dict) -> dict:
    ok = m["status"] == Status.SUCCESS
    settle = m["settling_time"][ok]
    ratio = m["parameter_error_final"][ok] / np.maximum(
        m["parameter_error_initial"][ok], 1e-300
    )
    return {
        "controller": name,
        "n": int(ok.size),
        "failures": int(np.sum(~ok)),
        "ise_median": _median(m["ise"][ok]),
        "ise_p95": float(np.percentile(m["ise"][ok], 95)) if ok.any() else float("nan"),
        "peak_torque_median": _median(m["peak_torque"][ok]),
        "peak_torque_max": float(np.max(m["peak_torque"][ok])) if ok.any() else float("nan"),
        "settling_time_median": _median(settle),
        "not_settled": int(np.sum(~np.isfinite(settle))),
        "qbar_final_median": _median(m["qbar_final_norm"][ok]),
        "parameter_error_ratio_median": _median(ratio),
        "lyapunov_max_increase": float(np.max(m["lyapunov_max_increase"][ok]))
        if ok.any()
        else float("nan"),
    }


def default_controllers(
    system: MechanicalSystem | None = None,
    trajectory: AbstractTrajectory | None = None,
    gains: Gains | None = None,
    *,
    names=tuple(CONTROLLERS),
    adaptation: AbstractAdaptation | None = None,
) -> dict[str, AbstractController]:
    """The controllers of `CONTROLLERS` with matched gains (module docstring), by name.

    **Arguments:**

    - `system`, `trajectory`, `gains`: default the paper's 2R arm, sinusoid and gains.
    - `names`: which of ``CONTROLLERS`` (``"nominal"``, ``"ph_adaptive"``,
      ``"slotine_li"``, ``"computed_torque"``, ``"pd_plus"``; all by default), in order.
    - `adaptation`: e.g. `Projection`: modifies the update of the adaptive laws (PH and
      Slotine-Li).

    **Returns:** ``{name: controller}``, what `compare` takes.

    **Raises:** `ValueError` for an unknown name, `names` given as one string or empty,
    or an `adaptation` that is not an `AbstractAdaptation`.
    """
    system = planar_2r() if system is None else system
    trajectory = paper_trajectory() if trajectory is None else trajectory
    gains = paper_gains() if gains is None else gains
    if isinstance(names, str):
        raise ValueError(
            f"`names` must be a sequence of names, got the string {names!r}; "
            f"write ({names!r},)."
        )
    if not names:
        raise ValueError("`names` is empty.")
    if adaptation is not None and not isinstance(adaptation, AbstractAdaptation):
        raise ValueError(
            "`adaptation` must be an AbstractAdaptation (Projection, SigmaModification, "
            f"DeadZone), got {type(adaptation).__name__}."
        )
    built = {}
    for name in names:
        if name not in CONTROLLERS:
            raise ValueError(f"Unknown controller {name!r}; choose from {list(CONTROLLERS)}.")
        law = CONTROLLERS[name]
        adaptive = adaptation is not None and issubclass(law, AbstractAdaptiveLaw)
        built[name] = (
            law(system, trajectory, gains, adaptation)
            if adaptive
            else law(system, trajectory, gains)
        )
    return built


def _named(controllers) -> dict[str, AbstractController]:
    """`controllers` as ``{name: controller}``: a mapping as given, a sequence named by
    `CONTROLLERS` (or the class name where it is not there)."""
    if isinstance(controllers, AbstractController) or isinstance(controllers, str):
        raise ValueError(
            "`controllers` must be a sequence or a name -> controller mapping of "
            f"AbstractControllers, got one {type(controllers).__name__}; write [controller]."
        )
    if isinstance(controllers, Mapping):
        named = dict(controllers)
    else:
        names_of = {law: name for name, law in CONTROLLERS.items()}
        named = {}
        for controller in controllers:
            name = names_of.get(type(controller), type(controller).__name__)
            if name in named:
                raise ValueError(
                    f"Two controllers would both be called {name!r}; pass a mapping "
                    "{name: controller} to name them."
                )
            named[name] = controller
    if not named:
        raise ValueError("`controllers` is empty.")
    for name, controller in named.items():
        if not isinstance(controller, AbstractController):
            raise ValueError(
                f"`controllers[{name!r}]` must be an AbstractController (e.g. from "
                f"`default_controllers`), got {type(controller).__name__}."
            )
    return named


def _adaptation_name(controllers) -> str | None:
    """The adaptation of the adaptive laws, by type name (None: all plain)."""
    kinds = {
        type(c.adaptation).__name__
        for c in controllers.values()
        if isinstance(c, AbstractAdaptiveLaw) and not isinstance(c.adaptation, PlainAdaptation)
    }
    return None if not kinds else ", ".join(sorted(kinds))


def compare(
    system: MechanicalSystem,
    controllers: Sequence[AbstractController] | Mapping[str, AbstractController],
    *,
    n: int = 64,
    key: jax.Array | None = None,
    sampler=None,
    t1: float = 40.0,
    num_save: int = 401,
    settle_tol: float = 0.01,
    options: SolverOptions | None = None,
    chunk: int = 64,
    deployment: Deployment | None = None,
    batching=None,
) -> Comparison:
    """Run several controllers on one shared Monte Carlo set.

    Each controller is one `monte_carlo` run (one compile) on the same members.
    Settling time: when ``||qbar||`` last drops below `settle_tol` (``inf`` if it does
    not by ``t1``).

    **Main arguments:**

    - `system`: the `MechanicalSystem` the controllers were built for.
    - `controllers`: `AbstractController`s, as `monte_carlo` takes one: a
      ``{name: controller}`` mapping, or a sequence (named as in ``CONTROLLERS``, other
      laws by their class name). `default_controllers` builds the matched set.
    - `n`: the number of members (64).

    **Other arguments:**

    - `key`, `sampler`: the draws (`key` a ``jax.random.key``, ``None``:
      ``jax.random.key(0)``; default `UniformSampler()`: ``qbar(0)`` within +-0.5 rad,
      ``p0 = 0``, real parameters within +-20 % of Table I).
    - `t1`, `num_save`: 40 s saved at 401 points.
    - `settle_tol`: [rad] (0.01).
    - `options`: a `SolverOptions` (default ``solver_options("batch")``).
    - `chunk`: members per compiled call.
    - `deployment`: a `Deployment`: every controller runs sampled, with the same sensors,
      actuators and noise draws (``None``: the continuous loop).
    - `batching`: as in `monte_carlo` (default: `automatic_batching`'s choice).

    **Returns:** a `Comparison`.

    **Raises:** `ValueError` for `controllers` that are empty, one controller or not
    `AbstractController`s, two controllers of one name, a non-positive `n`, and as
    `monte_carlo`.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"`n` must be a positive int, got {n!r}.")
    built = _named(controllers)
    batch = dict(key=key, sampler=sampler, t1=t1, num_save=num_save, settle_tol=settle_tol)
    batch |= dict(options=options, chunk=chunk, progress=False, deployment=deployment)
    batch |= dict(batching=batching)
    metrics, timings, first = {}, {}, None
    for name, controller in built.items():
        result = monte_carlo(system, controller, n, **batch)
        first = result if first is None else first
        metrics[name] = _comparison_metrics(result, system.nominal)
        timings[name] = result.info["wall_time_s"]
    gains = {name: c.gains.diagonals() for name, c in built.items()}
    matched = all(g == next(iter(gains.values())) for g in gains.values())
    info = {
        "n": n,
        "key": key_json(jax.random.key(0) if key is None else key),
        "t1": float(t1),
        "num_save": int(num_save),
        "settle_tol": float(settle_tol),
        "gains": next(iter(gains.values())) if matched else gains,
        "parameter_names": list(system.parameter_names),
        "devices": first.info["devices"],
        "wall_time_s": timings,
        "deployment": first.info["deployment"],
        "adaptation": _adaptation_name(built),
    }
    return Comparison(
        names=tuple(built),
        metrics=metrics,
        ts=first.ts,
        q0=first.q0,
        p0=first.p0,
        params_real=first.params_real,
        settle_tol=float(settle_tol),
        info=info,
    )


# -- report -----------------------------------------------------------------------------

_COLUMNS = (
    ("ISE med", "ise_median", "{:.4f}"),
    ("peak |u| med", "peak_torque_median", "{:.2f}"),
    ("peak |u| max", "peak_torque_max", "{:.2f}"),
    ("settle med [s]", "settling_time_median", "{:.2f}"),
    ("unsettled", "not_settled", "{:d}"),
    ("|zbar| T/0 med", "parameter_error_ratio_median", "{:.3f}"),
    ("failures", "failures", "{:d}"),
)


def format_table(comparison: Comparison, markdown: bool = False) -> str:
    """The comparison table (statistics over each controller's successful members).

    **Arguments:**

    - `comparison`: a `Comparison`.
    - `markdown`: a Markdown table (for compare.md) instead of plain text.

    **Returns:** the table, a string.
    """
    head = ["controller", *(c[0] for c in _COLUMNS)]
    body = [
        [LABELS.get(r["controller"], r["controller"])]
        + [fmt.format(r[key]) for _, key, fmt in _COLUMNS]
        for r in comparison.rows()
    ]
    if markdown:
        head = [h.replace("|", "\\|") for h in head]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in body])
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body, strict=True)]
    fmt_row = "  ".join(f"{{:{'<' if i == 0 else '>'}{w}s}}" for i, w in enumerate(widths))
    return "\n".join(fmt_row.format(*row) for row in [head, *body])


def write_comparison(
    comparison: Comparison, out, run_id: str | None = None, extra: dict | None = None
) -> pathlib.Path:
    """Write compare.json and compare.md (the table) into `out`; returns the folder.
    (The figure, `phadapt.plot.comparison`, is drawn by the caller.) `run_id`, if given,
    is recorded in compare.json (`phadapt._io.RunFolder`), and so are the fields of
    `extra` (the command line's ``seed``)."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    extra = dict(extra or {}) | ({} if run_id is None else {"run_id": run_id})
    write_json(out / "compare.json", {"rows": comparison.rows(), **comparison.info, **extra})
    write_text(out / "compare.md", format_table(comparison, markdown=True) + "\n")
    return out
