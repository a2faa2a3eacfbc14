"""Controllers side by side on one shared Monte Carlo set, with matched gains.

Every controller gets the same `Gains` (Kp, Kd, Ka), read as gains of matched stiffness
and damping: the PH laws use them as written; Slotine-Li as ``K = Kd``,
``Lambda = Kd^{-1} Kp``, ``Gamma = Ka`` (so ``K s = Kd ybar + Kp qbar``); computed torque
and PD+ feed back ``-Kp qbar - Kd ybar`` in torque units. Every controller is solved on
the same members: member ``i`` is drawn once, from ``jax.random.fold_in(key, i)`` with
the Monte Carlo sampler (`phadapt.UniformSampler` by default), so the set is the one
``phadapt.monte_carlo`` draws for the same seed and sampler.
"""

import json
import pathlib
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._closed_loop import Status
from ._computed_torque import ComputedTorque, PDPlusFeedforward
from ._controller import AbstractController, AdaptivePH, NominalTracking
from ._custom_types import Array, Float, Int
from ._gains import Gains
from ._models import paper_gains, paper_trajectory, planar_2r
from ._montecarlo import (
    Sample,
    SolverOptions,
    UniformSampler,
    _member_solution,
    settling_time,
    solver_options,
)
from ._slotine_li import SlotineLi
from ._system import MechanicalSystem
from ._trajectory import AbstractTrajectory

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


class MemberMetrics(eqx.Module):
    """Per-member results (leading axis: members), computed inside the compiled solve.

    `peak_torque` is ``max_t max_i |u_i|`` over the saved times; `parameter_error_*`
    are ``||theta_hat - theta_real||`` at ``t = 0`` (the nominal model) and at the end
    (for non-adaptive laws they are equal); `lyapunov_max_increase` is the largest rise
    of the controller's `lyapunov` between saved times relative to its initial value
    (a certificate check for the adaptive laws).
    """

    status: Int[Array, ""]
    ise: Float[Array, ""]
    peak_torque: Float[Array, ""]
    settling_time: Float[Array, ""]
    qbar_final_norm: Float[Array, ""]
    parameter_error_initial: Float[Array, ""]
    parameter_error_final: Float[Array, ""]
    lyapunov_max_increase: Float[Array, ""]
    qbar_norm: Float[Array, " t"]


def _member(system, controller, sample: Sample, ts, options: SolverOptions, tol):
    sol = _member_solution(system, controller, sample, ts, options)
    norm = jnp.linalg.norm(sol.qbar, axis=1)
    return MemberMetrics(
        status=sol.status,
        ise=sol.ise[-1],
        peak_torque=jnp.max(jnp.abs(sol.u)),
        settling_time=settling_time(ts, norm, tol),
        qbar_final_norm=norm[-1],
        parameter_error_initial=jnp.linalg.norm(system.nominal - sample.theta),
        parameter_error_final=jnp.linalg.norm(sol.estimates[-1] - sample.theta),
        lyapunov_max_increase=jnp.max(jnp.diff(sol.lyapunov)) / sol.lyapunov[0],
        qbar_norm=norm,
    )


@eqx.filter_jit
def _chunk(system, controller, samples: Sample, ts, options, tol) -> MemberMetrics:
    return jax.vmap(lambda s: _member(system, controller, s, ts, options, tol))(samples)


@eqx.filter_jit
def _draw(sampler, key, indices, system, controller) -> Sample:
    return jax.vmap(lambda i: sampler(jax.random.fold_in(key, i), i, system, controller))(
        indices
    )


def _solve_all(system, controller, samples: Sample, ts, options, tol, chunk) -> dict:
    n = samples.q0.shape[0]
    parts = []
    for start in range(0, n, chunk):
        idx = np.arange(start, start + chunk)
        idx = np.minimum(idx, n - 1)  # pad the last chunk: one shape, one compile
        part = jax.tree_util.tree_map(lambda x, idx=idx: x[idx], samples)
        parts.append(_chunk(system, controller, part, ts, options, tol))
    merged = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[:n], *parts)
    return {
        name: np.asarray(getattr(merged, name)) for name in MemberMetrics.__dataclass_fields__
    }


class Comparison(eqx.Module):
    """Results of `compare`: `metrics[name][field]` per member (see `MemberMetrics`),
    the shared inputs `q0`, `p0`, `params_real`, the save times `ts` and `info`."""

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


def _build(name: str, system, trajectory, gains) -> AbstractController:
    if name not in CONTROLLERS:
        raise ValueError(f"Unknown controller {name!r}; choose from {list(CONTROLLERS)}.")
    return CONTROLLERS[name](system, trajectory, gains)


def compare(
    system: MechanicalSystem | None = None,
    trajectory: AbstractTrajectory | None = None,
    gains: Gains | None = None,
    *,
    controllers=tuple(CONTROLLERS),
    n: int = 64,
    seed: int = 0,
    sampler=None,
    t1: float = 40.0,
    num_save: int = 401,
    settle_tol: float = 0.01,
    options: SolverOptions | None = None,
    chunk: int = 64,
) -> Comparison:
    """Run `controllers` (names of `CONTROLLERS`) on one shared Monte Carlo set.

    Defaults: the paper's 2R arm, sinusoid and gains; ``n = 64`` members from
    `UniformSampler()` (``qbar(0)`` within +-0.5 rad, ``p0 = 0``, real parameters within
    +-20 % of Table I); 40 s saved at 401 points; Tsit5 at rtol 1e-6 (`solver_options`).
    Settling time: when ``||qbar||`` last drops below `settle_tol` [rad] (``inf`` if it
    does not by ``t1``). Each controller compiles once; members run vmapped in chunks.
    """
    system = planar_2r() if system is None else system
    trajectory = paper_trajectory() if trajectory is None else trajectory
    gains = paper_gains() if gains is None else gains
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"`n` must be a positive int, got {n!r}.")
    if not controllers:
        raise ValueError("`controllers` is empty.")
    built = {name: _build(name, system, trajectory, gains) for name in controllers}
    sampler = UniformSampler() if sampler is None else sampler
    options = solver_options() if options is None else options
    ts = jnp.linspace(0.0, float(t1), int(num_save))
    key = jax.random.key(seed)
    first = next(iter(built.values()))
    samples = _draw(sampler, key, jnp.arange(n), system, first)
    chunk = max(1, min(int(chunk), n))
    metrics, timings = {}, {}
    for name, controller in built.items():
        start = time.perf_counter()
        metrics[name] = _solve_all(system, controller, samples, ts, options, settle_tol, chunk)
        timings[name] = time.perf_counter() - start
    info = {
        "n": n,
        "seed": seed,
        "t1": float(t1),
        "num_save": int(num_save),
        "settle_tol": float(settle_tol),
        "gains": gains.diagonals(),
        "parameter_names": list(system.parameter_names),
        "wall_time_s": timings,
    }
    return Comparison(
        names=tuple(built),
        metrics=metrics,
        ts=np.asarray(ts),
        q0=np.asarray(samples.q0),
        p0=np.asarray(samples.p0),
        params_real=np.asarray(samples.theta),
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
    """The comparison table (statistics over each controller's successful members)."""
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


def plot_comparison(comparison: Comparison):
    """Median and 5-95 % band of ``||qbar||(t)`` per controller; ISE and peak torque."""
    from ._plotting import plt

    fig, ax = plt.subplots(1, 3, figsize=(14, 4), constrained_layout=True)
    ts = comparison.ts
    data_ise, data_u = [], []
    for name in comparison.names:
        m = comparison.metrics[name]
        ok = m["status"] == Status.SUCCESS
        if ok.any():
            lo, mid, hi = np.percentile(m["qbar_norm"][ok], (5, 50, 95), axis=0)
            (line,) = ax[0].semilogy(ts, mid, label=LABELS.get(name, name))
            ax[0].fill_between(ts, lo, hi, color=line.get_color(), alpha=0.15)
        data_ise.append(m["ise"][ok])
        data_u.append(m["peak_torque"][ok])
    ax[0].axhline(comparison.settle_tol, color="0.5", ls=":", lw=0.8)
    ax[0].set(xlabel="time [s]", ylabel=r"$\|\bar q\|$ [rad]", title="tracking error")
    ax[0].legend(fontsize=8)
    short = list(comparison.names)
    ax[1].boxplot(data_ise, tick_labels=short)
    ax[1].set(yscale="log", ylabel=r"$\int \|\bar q\|^2 dt$", title="integral squared error")
    ax[2].boxplot(data_u, tick_labels=short)
    ax[2].set(ylabel=r"$\max_t \max_i |u_i|$", title="peak torque")
    for a in ax:
        a.grid(alpha=0.3)
    for a in ax[1:]:
        a.tick_params(axis="x", rotation=30)
    return fig


def _json(x):
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_comparison(comparison: Comparison, out) -> pathlib.Path:
    """Write compare.json, compare.md (the table) and compare.png into `out`."""
    from ._plotting import save

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = [{k: _json(v) for k, v in r.items()} for r in comparison.rows()]
    summary = {"rows": rows, **comparison.info}
    (out / "compare.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "compare.md").write_text(format_table(comparison, markdown=True) + "\n")
    save(plot_comparison(comparison), out / "compare.png")
    return out
