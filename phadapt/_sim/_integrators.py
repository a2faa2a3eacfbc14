"""Explicit Runge-Kutta steps with their stages unrolled in Python.

diffrax runs the stages of an ERK step in an inner ``while_loop`` over a stage buffer;
under ``vmap`` on CPU that bookkeeping costs more than the closed loop's own right-hand
side (benchmarks/README.md). `UnrolledERK` wraps a user's FSAL ERK solver (Tsit5, Dopri5)
and takes the same step with the stages written out: same tableau, FSAL, error estimate
and dense output, so the solution is the solver's own to rounding. It pays only in a
vmapped solve compiled to run long (a Monte Carlo chunk, the tuning cost): each stage is
one more inlined copy of the right-hand side to compile, and without the vmap's masks
diffrax's loop costs no more at run time (`integrate`'s `unroll`). `ClassicalRK4` is the
fixed-step method of the hand-written numba baseline.
"""

from typing import ClassVar

import diffrax
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import jax.tree_util as jtu


def _combine(y0, coeffs, ks):
    """``y0 + sum_j coeffs[j] ks[j]``, skipping zero coefficients (unrolled at trace time)."""
    pairs = [(float(a), k) for a, k in zip(coeffs, ks, strict=False) if a != 0]

    def leaf(y, *k_leaves):
        for (a, _), k in zip(pairs, k_leaves, strict=True):
            y = y + a * k
        return y

    return jtu.tree_map(leaf, y0, *[k for _, k in pairs])


class UnrolledERK(diffrax.AbstractAdaptiveSolver):
    """The step of the wrapped FSAL explicit Runge-Kutta `solver`, stages unrolled.

    A wrapper (as ``diffrax.HalfSolver`` is), so the user's solver and its fields are
    kept; only ``step`` is written anew.
    """

    solver: diffrax.AbstractERK

    @property
    def term_structure(self):
        return self.solver.term_structure

    @property
    def interpolation_cls(self):  # the wrapped solver's dense output
        return self.solver.interpolation_cls

    @property
    def term_compatible_contr_kwargs(self):
        return self.solver.term_compatible_contr_kwargs

    def order(self, terms):
        return self.solver.order(terms)

    def error_order(self, terms):
        return self.solver.error_order(terms)

    def strong_order(self, terms):
        return self.solver.strong_order(terms)

    def init(self, terms, t0, t1, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        tableau = self.solver.tableau
        control = terms.contr(t0, t1)
        # Trace the vector field once and call it per stage (the stages still compile
        # into one fused program; tracing it per stage would multiply the trace time).
        vf = jax.jit(lambda t, y: terms.vf(t, y, args))
        f0 = jax.lax.cond(eqxi.unvmap_any(made_jump), lambda: vf(t0, y0), lambda: solver_state)
        ks = [terms.prod(f0, control)]
        y_stage, f_stage = y0, f0
        for a_row, c in zip(tableau.a_lower, tableau.c, strict=True):
            y_stage = _combine(y0, a_row, ks)
            f_stage = vf(t0 + float(c) * (t1 - t0), y_stage)
            ks.append(terms.prod(f_stage, control))
        y1 = y_stage if tableau.ssal else _combine(y0, tableau.b_sol, ks)
        y_error = _combine(jtu.tree_map(jnp.zeros_like, y0), tableau.b_error, ks)
        dense_info = dict(y0=y0, y1=y1, k=jtu.tree_map(lambda *k: jnp.stack(k), *ks))
        return y1, y_error, dense_info, f_stage, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)


#: Solvers whose steps `fast_solver` unrolls: FSAL ERKs with Tsit5's or Dopri5's layout.
_UNROLLABLE = (diffrax.Tsit5, diffrax.Dopri5)

#: Right-hand sides above this many jaxpr equations keep diffrax's own stage loop: there
#: the loop's bookkeeping is small beside the right-hand side, and unrolling only puts
#: one more copy of it per stage into the program (the 7-DoF Panda's adaptive loop, ~9500
#: equations: the same solve time, its chunk compiled in 37 s instead of 53 s; the
#: paper's 2R arm has ~450, ``chain:7`` ~1300, where unrolling pays; benchmarks/README.md).
UNROLL_MAX_EQUATIONS = 4000


def _num_equations(jaxpr) -> int:
    """Equations of a jaxpr, counting those of the jaxprs it calls."""
    total = 0
    for eqn in jaxpr.eqns:
        total += 1
        for value in eqn.params.values():
            inner = getattr(value, "jaxpr", value)
            if hasattr(inner, "eqns"):
                total += _num_equations(inner)
    return total


def fast_solver(solver: diffrax.AbstractSolver, field=None, t0=None, y0=None, args=None):
    """`solver` wrapped in `UnrolledERK` if it is Tsit5 or Dopri5; others as they are.

    Given the right-hand side (`field`, with `t0`, `y0`, `args` to trace it at), one of
    more than `UNROLL_MAX_EQUATIONS` equations keeps the solver's own stage loop."""
    if type(solver) not in _UNROLLABLE:
        return solver
    if field is not None:
        closed = jax.make_jaxpr(field)(t0, y0, args)
        if _num_equations(closed.jaxpr) > UNROLL_MAX_EQUATIONS:
            return solver
    return UnrolledERK(solver)


def integrate(field, y0, ts, args, options, stepsize_controller=None, *, unroll=False):
    """``diffeqsolve`` of ``y' = field(t, y, args)`` over ``[ts[0], ts[-1]]``, saved at
    `ts`, with `options` (a `SolverOptions`; `stepsize_controller` replaces its own).
    With `unroll`, the solver's stages are unrolled where `fast_solver` finds it pays:
    for solves that are vmapped and compiled to run many steps. Failures are returned in
    ``result``, never raised."""
    solver = fast_solver(options.solver, field, ts[0], y0, args) if unroll else options.solver
    return diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        solver,
        t0=ts[0],
        t1=ts[-1],
        dt0=options.dt0,
        y0=y0,
        args=args,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=stepsize_controller or options.stepsize_controller,
        max_steps=options.max_steps,
        adjoint=options.adjoint,
        throw=False,
    )


class ClassicalRK4(diffrax.AbstractSolver):
    """Classical 4th-order Runge-Kutta (the numba baseline's method), for fixed steps only
    (diffrax has no RK4); stages unrolled. Linear interpolation between steps: save at
    step boundaries (``ts`` on multiples of the step) for 4th-order saved states. Use it
    as ``solver_options(solver=ClassicalRK4(), fixed_step=h)``.

    **Arguments:** none.
    """

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation

    def order(self, terms):
        return 4

    def init(self, terms, t0, t1, y0, args):
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        vf = jax.jit(lambda t, y: terms.vf_prod(t, y, args, terms.contr(t0, t1)))
        half = 0.5 * (t1 - t0)
        k1 = vf(t0, y0)
        k2 = vf(t0 + half, y0 + 0.5 * k1)
        k3 = vf(t0 + half, y0 + 0.5 * k2)
        k4 = vf(t1, y0 + k3)
        y1 = y0 + (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0
        return y1, None, dict(y0=y0, y1=y1), None, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)
