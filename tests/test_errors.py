"""Bad input gets a clear error that says what to change."""

import jax.numpy as jnp
import numpy as np
import pytest

import phadapt
from phadapt._systems import (
    PAPER_CONSTANTS,
    RobotDynamics,
    planar_2r_damping,
    planar_2r_mass_matrix,
)


def test_non_affine_parameter_is_named(paper):
    _, gains, trajectory = paper
    constants = {k: v for k, v in PAPER_CONSTANTS.items() if k != "l1"}
    system = phadapt.MechanicalSystem(
        mass_matrix=planar_2r_mass_matrix,
        damping=planar_2r_damping,
        dof=2,
        uncertain={
            "m1": (1.2, 1.0),
            "m2": (1.2, 1.0),
            "d1": (0, 1),
            "d2": (0, 1),
            "l1": (1.1, 1.0),
        },
        constants=constants,
    )
    ka = phadapt.Gains.diagonal([20.0, 20.0], [10.0, 10.0], [1.0] * 5)
    with pytest.raises(ValueError, match=r"A\.4.*mass_matrix.*'l1'"):
        phadapt.AdaptivePH(system, trajectory, ka)
    del gains


def test_product_of_parameters_is_not_affine():
    with pytest.raises(ValueError, match=r"A\.4.*\['a', 'b'\]"):
        system = phadapt.MechanicalSystem(
            mass_matrix=lambda q, th: jnp.reshape(1.0 + th["a"] * th["b"], (1, 1)),
            dof=1,
            uncertain={"a": (1.0, 1.0), "b": (1.0, 2.0)},
        )
        phadapt.AdaptivePH(
            system, phadapt.Sinusoid([1.0]), phadapt.Gains.diagonal([1.0], [1.0], [1.0, 1.0])
        )


def test_mass_matrix_not_positive_definite():
    with pytest.raises(ValueError, match="not positive definite"):
        phadapt.MechanicalSystem(
            mass_matrix=lambda q, th: jnp.array([[1.0, 2.0], [2.0, 1.0]]) * th["m"],
            dof=2,
            uncertain={"m": (1.0, 1.0)},
        )


def test_mass_matrix_wrong_shape():
    with pytest.raises(ValueError, match=r"must return a \(2, 2\) array"):
        phadapt.MechanicalSystem(
            mass_matrix=lambda q, th: jnp.eye(3) * th["m"], dof=2, uncertain={"m": (1.0, 1.0)}
        )


def _diag_mass(q, th):
    return jnp.diag(jnp.array([2.0, 1.0 + jnp.cos(q[1]) ** 2])) * th["m"]


@pytest.mark.parametrize(
    "changes, message",
    [
        (
            {"mass_matrix": lambda q, th: jnp.array([[2.0, 0.5], [0.0, 2.0]]) * th["m"]},
            r"`mass_matrix` is not symmetric at q=",
        ),
        ({"damping": lambda q, qd, th: -jnp.eye(2)}, r"`damping` is not positive semidefinite"),
        ({"damping": lambda q, qd, th: jnp.eye(3)}, r"`damping` must return a \(2, 2\) array"),
        ({"potential": lambda q, th: q * th["m"]}, r"`potential` must return a scalar"),
        (
            {
                "fast_paths": RobotDynamics(
                    mass_action=lambda q, v, th: 2.0 * _diag_mass(q, th) @ v
                )
            },
            r"`mass_action\(q, v, params\)` must equal",
        ),
        ({"uncertain": {"m": (1.0, float("nan"))}}, r"real parameter values contain NaN"),
        ({"constants": {"g": float("inf")}}, r"constant `g` is NaN or inf"),
        (
            {"damping": lambda q, qd, th: jnp.eye(2) / q[0]},
            r"`damping` returns NaN or inf at q=",
        ),
        (
            {"mass_matrix": lambda q, th: _diag_mass(q, th) * th["m"] ** 5000},
            r"`mass_matrix` returns NaN or inf at q=\[0\. 0\.\] with the real parameters",
        ),
    ],
)
def test_each_model_check_refuses_its_case(changes, message):
    """Every eager check of a new MechanicalSystem, against a model broken in that way
    only (the others pass: the unbroken model builds)."""
    model = dict(
        mass_matrix=_diag_mass,
        dof=2,
        uncertain={"m": (1.0, 1.2)},
        potential=lambda q, th: th["m"] * jnp.sum(1.0 - jnp.cos(q)),
        damping=lambda q, qd, th: 0.1 * jnp.eye(2),
        fast_paths=RobotDynamics(mass_action=lambda q, v, th: _diag_mass(q, th) @ v),
    )
    phadapt.MechanicalSystem(**model)
    with pytest.raises(ValueError, match=message):
        phadapt.MechanicalSystem(**{**model, **changes})


def test_wrong_shapes_of_state_and_gains(paper):
    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    with pytest.raises(ValueError, match=r"`q0` must have shape \(2,\)"):
        phadapt.simulate(system, controller, q0=[0.0, 0.0, 0.0])
    bad = phadapt.Gains.diagonal([1.0, 1.0], [1.0, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match=r"`ka` must be \(4, 4\)"):
        phadapt.AdaptivePH(system, trajectory, bad)
    with pytest.raises(ValueError, match="trajectory returns shape"):
        phadapt.AdaptivePH(system, phadapt.Sinusoid([1.0, 1.0, 1.0]), gains)


def test_nan_initial_state(paper):
    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    with pytest.raises(ValueError, match="`p0` contains NaN"):
        phadapt.simulate(system, controller, p0=[np.nan, 0.0])


def test_gains_must_be_positive_definite():
    with pytest.raises(ValueError, match="`kd` must be positive definite"):
        phadapt.Gains.diagonal([1.0, 1.0], [-1.0, 1.0], [1.0])


def test_jit_takes_compile_options_only_at_the_top_level(monkeypatch):
    """phadapt's own programs compile with `compiler_options` when called outside any
    trace, and without them inside one (JAX refuses options on a nested jit, even where
    every argument is concrete); the user's choice in ``XLA_FLAGS`` wins."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from phadapt import _compile

    expected = {"xla_cpu_use_fusion_emitters": False} if jax.default_backend() == "cpu" else {}
    assert _compile.compiler_options() == expected
    built = []
    filter_jit = eqx.filter_jit
    monkeypatch.setattr(
        eqx, "filter_jit", lambda fn, **kwargs: built.append(kwargs) or filter_jit(fn, **kwargs)
    )
    f = _compile.jit(lambda x: jnp.sin(x) + x)
    assert float(f(jnp.array(1.0))) == pytest.approx(np.sin(1.0) + 1.0, rel=1e-15)
    nested = jax.jit(lambda: f(jnp.array(1.0)))  # concrete argument, inside a trace
    assert float(nested()) == pytest.approx(np.sin(1.0) + 1.0, rel=1e-15)
    assert float(f(jnp.array(2.0))) == pytest.approx(np.sin(2.0) + 2.0, rel=1e-15)
    assert built == [{"compiler_options": expected or None}, {"compiler_options": None}]
    _compile.jit(lambda x: x, xla_defaults=True)  # e.g. the gradient: no options anywhere
    assert built[2:] == [{}]
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    assert _compile.compiler_options.__wrapped__() == {}


def test_one_shot_compiles_only_where_asked(monkeypatch):
    """A `jit` function's ``one_shot`` twin (a model's checks, the A.4 check) compiles
    without LLVM's optimisation, cached apart from the optimised program, in any thread
    that calls it; the function itself, in any thread, stays optimised; the numbers are
    the same."""
    import concurrent.futures

    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from phadapt import _compile

    if jax.default_backend() != "cpu":
        pytest.skip("the one-shot option is XLA:CPU's")
    usual = _compile.compiler_options()
    assert _compile.one_shot_compiler_options() == usual | {"xla_backend_optimization_level": 0}
    built = []
    filter_jit = eqx.filter_jit
    monkeypatch.setattr(
        eqx, "filter_jit", lambda fn, **kwargs: built.append(kwargs) or filter_jit(fn, **kwargs)
    )
    f = _compile.jit(lambda x: jnp.sin(x) * x)
    once = float(f.one_shot(jnp.array(0.7)))
    with concurrent.futures.ThreadPoolExecutor(1) as pool:  # another thread: not asked
        other = pool.submit(f, jnp.array(0.7)).result()
    # The same arithmetic, optimised or not (to rounding: LLVM may contract differently).
    assert float(f(jnp.array(0.7))) == pytest.approx(once, rel=1e-14)
    assert float(other) == pytest.approx(once, rel=1e-14)
    options = [b["compiler_options"] for b in built]
    assert options == [_compile.one_shot_compiler_options(), usual or None]
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        assert float(pool.submit(f.one_shot, jnp.array(0.7)).result()) == once
    assert len(built) == 2  # the one-shot program was reused
    assert f.one_shot is f.one_shot.one_shot
    g = _compile.jit(lambda x: jnp.cos(x), one_shot=True)
    assert float(g(jnp.array(0.7))) == pytest.approx(np.cos(0.7), rel=1e-15)
    assert built[2:] == [{"compiler_options": _compile.one_shot_compiler_options()}]
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=2")
    assert _compile.one_shot_compiler_options.__wrapped__() == usual


def test_host_checked_jit_keeps_checks_without_host_callbacks():
    """Called from the host, an equinox check compiles to a NaN (no host callback, so the
    program can be cached); inside the user's own trace it still raises."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    from phadapt._compile import host_checked_jit

    checked = host_checked_jit(lambda x: eqx.error_if(x, x > 0, "x must not be positive"))
    assert float(checked(jnp.array(-1.0))) == -1.0
    assert np.isnan(float(checked(jnp.array(1.0))))
    text = checked.jitted.lower(jnp.array(1.0)).as_text()
    assert "callback" not in text
    with pytest.raises(Exception, match="x must not be positive"):
        jax.block_until_ready(jax.jit(checked)(jnp.array(1.0)))
    # The NaN mode does not leak into checks traced elsewhere with the same shapes.
    plain = eqx.filter_jit(lambda x: eqx.error_if(x, x > 0, "still raises"))
    with pytest.raises(Exception, match="still raises"):
        jax.block_until_ready(plain(jnp.array(1.0)))
