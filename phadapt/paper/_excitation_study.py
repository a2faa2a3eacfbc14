"""The paper's 2R arm under three references: how much each excites the regressor (31)
on the desired motion and along the adaptive loop, and what the estimates learn."""

import jax.numpy as jnp

from .._analysis import desired_excitation, solution_excitation
from .._controllers import AdaptivePH, Sinusoid, paper_gains
from .._sim import simulate
from .._systems import planar_2r


def study_references() -> dict:
    """The references of `excitation_study`: the paper's, a four times slower one, a
    constant. (A function, not a module constant: building arrays at import would start
    the XLA backend before the command line can set its flags.)"""
    return {
        "paper sinusoid sin(t)": Sinusoid((1.0, 1.0), (1.0, 1.0)),
        "slow sinusoid sin(t/4)": Sinusoid((1.0, 1.0), (0.25, 0.25)),
        "constant (0.5, -0.3)": Sinusoid((0.0, 0.0), (1.0, 1.0), offset=(0.5, -0.3)),
    }


def excitation_study(t1: float = 40.0, window: float = 10.0, num_save: int = 801) -> dict:
    """The paper's 2R case under three references (the paper's sinusoid, a slow sinusoid, a
    constant): the PE level on the desired motion and along the adaptive closed loop, and
    the final parameter error.

    **Arguments:**

    - `t1`: the horizon [s]; `window`: the excitation window [s]; `num_save`: samples.

    **Returns:** ``{reference: {"level_desired", "level_closed_loop",
    "parameter_error_final", "qbar_final_norm"}}`` (``parameter_error_final``:
    ``||estimates(t1) - real||``).
    """
    system, gains = planar_2r(), paper_gains()
    out = {}
    for name, reference in study_references().items():
        controller = AdaptivePH(system, reference, gains)
        sol = simulate(system, controller, t1=t1, num_save=num_save)
        desired = desired_excitation(system, reference, gains, window=window, t1=t1, dt=0.05)
        along = solution_excitation(system, controller, sol, window)
        out[name] = {
            "level_desired": float(desired.level),
            "level_closed_loop": float(along.level),
            "parameter_error_final": float(jnp.linalg.norm(sol.estimates[-1] - system.real)),
            "qbar_final_norm": float(jnp.linalg.norm(sol.qbar[-1])),
        }
    return out


def format_study(study: dict) -> str:
    """A plain-text table of `excitation_study`."""
    head = f"{'reference':26s}{'alpha desired':>15s}{'alpha loop':>13s}{'|zbar(T)|':>11s}"
    lines = [head + f"{'|qbar(T)|':>11s}"]
    for name, row in study.items():
        lines.append(
            f"{name:26s}{row['level_desired']:15.3e}{row['level_closed_loop']:13.3e}"
            f"{row['parameter_error_final']:11.3e}{row['qbar_final_norm']:11.3e}"
        )
    return "\n".join(lines)
