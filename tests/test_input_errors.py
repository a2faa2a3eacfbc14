"""Bad input is refused at the call, naming the argument and its value, instead of a deep
JAX/diffrax traceback, a NaN, a hang or a silently wrong answer: the public API, the
models' eager checks and the command line's arguments."""

import types

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TUNE

import phadapt
from phadapt import robots
from phadapt._batch import save_results, summarize
from phadapt._systems import (
    PAPER_CONSTANTS,
    RobotDynamics,
    planar_2r_damping,
    planar_2r_mass_matrix,
)
from phadapt._tuning import TuningCost, tune
from phadapt.cli import main
from phadapt.paper import RadialSampler


@pytest.fixture(scope="module")
def pendulum():
    return phadapt.pendulum()


SAMPLED = phadapt.Deployment  # built inside the tests: no arrays at import


# -- the closed loop: simulate, solve, initial_state -------------------------------------


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(t0=1.0, t1=0.5), r"`t1` must be after the start t0=1\.0, got t1=0\.5"),
        (dict(t1=0.0), r"`t1` must be after the start t0=0\.0, got t1=0\.0"),
        (dict(t1=np.nan), r"`t1` must be finite, got nan"),
        (dict(t0=np.inf), r"`t0` must be finite, got inf"),
        (dict(num_save=2.7), r"`num_save` must be an integer >= 2, got 2\.7"),
        (dict(num_save="3"), r"`num_save` must be an integer >= 2, got '3'"),
        (dict(q0="ab"), r"`q0` must be an array of 2 numbers, got 'ab'"),
        (dict(ts="abc"), r"`ts` must be an array of times, got 'abc'"),
        (dict(throw="no"), r"`throw` must be True or False, got 'no'"),  # was truthy
    ],
)
def test_simulate_names_the_bad_argument(paper_loop, kwargs, message):
    system, law = paper_loop
    with pytest.raises(ValueError, match=message):
        phadapt.simulate(system, law, **{"t1": 0.2, "num_save": 3, **kwargs})


def test_a_controller_built_for_another_system_is_refused(paper_loop, pendulum):
    """The controller keeps the sizes it was built for; used with a plant of other sizes
    it failed deep in a JVP ("jvp called with different primal and tangent shapes")."""
    system, law = paper_loop
    message = (
        r"built for a system with dof=2 and 4 uncertain parameters; this `system` has dof=1"
    )
    x0 = phadapt.initial_state(system, law)
    ts = jnp.linspace(0.0, 0.2, 3)
    calls = (
        lambda: phadapt.initial_state(pendulum, law),
        lambda: phadapt.simulate(pendulum, law, t1=0.2, num_save=3),
        lambda: phadapt.solve(pendulum, law, x0, ts, options=phadapt.solver_options()),
        lambda: phadapt.monte_carlo(pendulum, law, 2, t1=0.2, num_save=3, progress=False),
        lambda: phadapt.tune(pendulum, law, steps=1, progress=False),
    )
    for call in calls:
        with pytest.raises(ValueError, match=message):
            call()
    with pytest.raises(ValueError, match="`system` must be a MechanicalSystem, got str"):
        phadapt.simulate("planar_2r", law)
    with pytest.raises(ValueError, match="`controller` must be an AbstractController"):
        phadapt.simulate(system, law.gains)


def test_solve_checks_its_inputs_before_diffrax(paper_loop):
    system, law = paper_loop
    x0 = phadapt.initial_state(system, law)
    ts = jnp.linspace(0.0, 0.2, 3)
    options = phadapt.solver_options()
    for bad_x0, bad_ts, bad_options, message in (
        (
            x0[:10],
            ts,
            options,
            r"`x0` must be the flat state of `initial_state`, shape \(11,\)",
        ),
        (x0, jnp.zeros(0), options, r"`ts` must be a non-empty 1-D array"),
        (x0, jnp.array([0.0, 0.2, 0.1]), options, r"`ts` must be strictly increasing"),
        (x0, ts, None, r"`options` must be a SolverOptions, got NoneType"),
    ):
        with pytest.raises(ValueError, match=message):
            phadapt.solve(system, law, bad_x0, bad_ts, options=bad_options)


def test_a_key_that_is_not_a_key_is_refused(paper_loop):
    system, law = paper_loop
    deployment = SAMPLED(sample_rate=100.0)
    with pytest.raises(ValueError, match=r"`key` must be a jax\.random\.key, got 0"):
        phadapt.simulate(system, law, t1=0.2, num_save=3, deployment=deployment, key=0)


# -- gains, trajectories, adaptation --------------------------------------------------


def test_gains_and_trajectories_refuse_what_they_would_mangle():
    # A matrix passed as a diagonal lost its off-diagonal terms silently.
    with pytest.raises(ValueError, match=r"`kp` must be a diagonal.*got shape \(2, 2\)"):
        phadapt.Gains.diagonal([[20.0, 5.0], [5.0, 20.0]], [10.0, 10.0], [1.0] * 4)
    with pytest.raises(ValueError, match="`kd` must be numbers, got 'a'"):
        phadapt.Gains.diagonal([1.0], "a", [1.0])
    with pytest.raises(ValueError, match="Gain `ka` must be numbers"):
        phadapt.Gains(np.eye(1), np.eye(1), "a")
    for kwargs, message in (
        (dict(frequency=[1.0, 1.0, 1.0]), r"`frequency` must be a scalar or one value per "),
        (dict(frequency=np.ones((2, 2))), r"`frequency` .* got shape \(2, 2\)"),
        (dict(phase=[0.0, 0.0, 0.0]), r"`phase` must be a scalar or one value per joint"),
        (dict(amplitude=[np.nan, 1.0]), r"`amplitude` must be finite"),
        (dict(frequency=np.inf), r"`frequency` must be finite"),
        (dict(amplitude="ab"), r"`amplitude`, `frequency`, `phase` and `offset` must be num"),
    ):
        with pytest.raises(ValueError, match=message):
            phadapt.Sinusoid(**{"amplitude": [1.0, 1.0], **kwargs})
    desired = phadapt.paper_trajectory()
    with pytest.raises(ValueError, match="`blend_time` must be positive and finite, got inf"):
        phadapt.BlendedTrajectory(desired, [0.1, 0.0], [0.0, 0.0], np.inf)
    with pytest.raises(ValueError, match=r"`q0` must be finite, got \[nan  0\.\]"):
        phadapt.BlendedTrajectory(desired, [np.nan, 0.0], [0.0, 0.0], 1.0)


def test_adaptations_refuse_values_that_break_the_law(paper):
    system, gains, trajectory = paper
    for build, message in (
        (
            lambda: phadapt.SigmaModification(np.inf),
            r"`sigma` must be finite and >= 0, got inf",
        ),
        (lambda: phadapt.SigmaModification("a"), r"`sigma` must be finite and >= 0, got 'a'"),
        (lambda: phadapt.DeadZone(np.inf), r"`width` must be finite and >= 0, got inf"),
        (  # was "needs lower <= upper"
            lambda: phadapt.Projection(jnp.array([0.0, np.nan]), jnp.ones(2)),
            r"Projection bounds must not be NaN",
        ),
        (
            lambda: phadapt.SigmaModification(0.1, prior=jnp.full(4, np.nan)),
            r"`prior` must be a finite vector",
        ),
    ):
        with pytest.raises(ValueError, match=message):
            build()
    short_prior = phadapt.SigmaModification(0.1, prior=jnp.zeros(3))
    for law in (phadapt.AdaptivePH, phadapt.SlotineLi):
        with pytest.raises(ValueError, match=r"`prior` needs 4 values .* got shape \(3,\)"):
            law(system, trajectory, gains, short_prior)
    # The diagonal-Ka check of Projection ran only on concrete gains inside `rate`, which
    # the compiled solve never has: a full Ka was projected wrongly, without a word.
    full_ka = np.eye(4) + 0.1 * (np.ones((4, 4)) - np.eye(4))
    full = phadapt.Gains(gains.kp, gains.kd, full_ka)
    with pytest.raises(ValueError, match="Projection onto a box needs a diagonal `ka`"):
        phadapt.AdaptivePH(
            system, trajectory, full, phadapt.Projection.relative(system.nominal)
        )


# -- gains and solver options: the cause named ----------------------------------------


def test_gains_refuse_non_symmetric_and_non_finite():
    eye = np.eye(2)
    for name, bad in (
        ("kp", dict(kp=[[20.0, 15.0], [-15.0, 20.0]])),
        ("kd", dict(kd=[[10.0, 1.0], [0.0, 10.0]])),
        ("ka", dict(ka=np.eye(4) + np.triu(np.ones((4, 4)), 1) * 0.1)),
    ):
        gains = {"kp": 20 * eye, "kd": 10 * eye, "ka": np.eye(4), **bad}
        with pytest.raises(ValueError, match=f"`{name}` must be symmetric"):
            phadapt.Gains(**gains)
    with pytest.raises(ValueError, match="`kp` must be finite"):
        phadapt.Gains(np.diag([0.0, np.inf]), eye, np.eye(4))
    phadapt.Gains(20 * eye, 10 * eye, np.eye(4))  # symmetric PD is fine


def test_solver_options_refuse_nonsense():
    for kwargs, match in (
        (dict(rtol=-1e-6), "rtol"),
        (dict(atol=0.0), "atol"),
        (dict(max_steps=0), "max_steps"),
        (dict(fixed_step=-0.01), "fixed_step"),
    ):
        with pytest.raises(ValueError, match=match):
            phadapt.solver_options(**kwargs)


# -- deployment, hardware, solver options ---------------------------------------------


def test_hardware_refuses_what_failed_inside_the_sampled_loop(paper_loop):
    system, law = paper_loop
    sensor, actuator = phadapt.Sensor, phadapt.Actuator
    for build, message in (
        (lambda: sensor(encoder_counts=2.5), r"`encoder_counts` must be an integer, got 2\.5"),
        (lambda: actuator(disturbance="sine"), "`disturbance` must be a Disturbance, got str"),
        (lambda: actuator(torque_limit="big"), "`torque_limit` must be a number or one per j"),
        (lambda: actuator(torque_limit=jnp.ones((2, 2))), r"`torque_limit` .* shape \(2, 2\)"),
        (
            lambda: phadapt.Disturbance("constant", [np.nan, 0.0]),
            "`amplitude` must be finite",
        ),
        (lambda: SAMPLED(blend_time=np.inf), "`blend_time` must be positive and finite"),
        (lambda: SAMPLED(sample_rate="100"), r"`sample_rate` must be a positive number.*'100'"),
    ):
        with pytest.raises(ValueError, match=message):
            build()
    # One value per joint, for a 2-joint arm: three were a broadcasting error in the loop.
    three = [0.01, 0.01, 0.01]
    for deployment, name in (
        (SAMPLED(100.0, sensor=sensor(q_noise=three)), "Sensor.q_noise"),
        (SAMPLED(100.0, actuator=actuator(jnp.array(three))), "Actuator.torque_limit"),
        (
            SAMPLED(
                100.0, actuator=actuator(disturbance=phadapt.Disturbance("constant", three))
            ),
            "Disturbance.amplitude",
        ),
    ):
        with pytest.raises(
            ValueError, match=rf"`{name}` must be a scalar or one value per joint"
        ):
            phadapt.simulate(system, law, t1=0.2, num_save=3, deployment=deployment)


def test_per_joint_sensor_noise_and_a_listed_prior_work_throughout(paper):
    """Valid input that failed late: per-joint `q_noise` (the sampled loop supports it)
    crashed `Sensor.ideal` and, after a whole Monte Carlo run, its summary; a `prior`
    given as a list failed inside the traced law (``tracer - list``)."""
    from phadapt._batch._montecarlo import describe

    system, gains, trajectory = paper
    noise = [1e-3, 2e-3]
    assert phadapt.Sensor(q_noise=[0.0, 0.0]).ideal
    assert not phadapt.Sensor(q_noise=noise).ideal
    phadapt.Deployment(sensor=phadapt.Sensor(q_noise=[0.0, 0.0]))  # continuous: ideal
    sensor = phadapt.Sensor(q_noise=noise, velocity="filtered", tau=0.01)
    summary = describe(SAMPLED(100.0, sensor=sensor))
    assert summary["q_noise"] == noise and summary["velocity_tau"] == 0.01
    sigma = phadapt.SigmaModification(0.1, prior=[0.0] * 4)
    law = phadapt.AdaptivePH(system, trajectory, gains, sigma)
    zeros = jnp.zeros(4)
    rate = jax.eval_shape(
        law.adaptation.rate, zeros, zeros, system.nominal, gains.ka, zeros[:2]
    )
    assert rate.shape == (4,)
    with pytest.raises(ValueError, match="`prior` must be numbers, got 'ab'"):
        phadapt.SigmaModification(0.1, prior="ab")


def test_solver_options_refuse_what_is_not_diffrax():
    pid = diffrax.PIDController(rtol=1e-6, atol=1e-8)
    adjoint = diffrax.RecursiveCheckpointAdjoint()
    for args, message in (
        (("tsit5", pid, None, 100, adjoint), r"`solver` must be a diffrax\.AbstractSolver"),
        (
            (diffrax.Tsit5(), "pid", None, 100, adjoint),
            "`stepsize_controller` must be a diffrax",
        ),
        (
            (diffrax.Tsit5(), pid, None, 100, None),
            "`adjoint` must be a diffrax.AbstractAdjoint",
        ),
    ):
        with pytest.raises(ValueError, match=message):
            phadapt.SolverOptions(*args)
    with pytest.raises(ValueError, match="`adjoint` must be a diffrax adjoint, got str"):
        phadapt.solver_options(adjoint="x")
    with pytest.raises(ValueError, match="`rtol` must be a positive number, got 'a'"):
        phadapt.solver_options(rtol="a")


# -- systems ----------------------------------------------------------------------------


def test_mechanical_system_refuses_malformed_arguments():
    def mass(q, th):
        return jnp.diag(jnp.stack([th["m"], th["m"]]))

    model = dict(mass_matrix=mass, dof=2, uncertain={"m": (1.0, 1.0)})
    for changes, message in (
        # One name, two values: num_parameters said 1, `nominal` held 2.
        ({"uncertain": {"m": ([1.0, 2.0], [1.0, 2.0])}}, r"`uncertain\['m'\]` must be a pair"),
        ({"uncertain": [("m", 1.0, 1.0)]}, "`uncertain` must be a mapping"),
        ({"uncertain": {"m": ("a", "b")}}, "`uncertain` values must be .* pairs of numbers"),
        ({"constants": [1.0]}, "`constants` must be a mapping"),
        ({"potential": "gravity"}, r"`potential` must be a function V\(q, params\)"),
        ({"damping": 3.0}, r"`damping` must be a function D\(q, q', params\)"),
        ({"dof": True}, "`dof` must be a positive int, got True"),
    ):
        with pytest.raises(ValueError, match=message):
            phadapt.MechanicalSystem(**{**model, **changes})


def test_case_name_must_be_a_string():
    with pytest.raises(ValueError, match="`name` must be a string, one of .*got int"):
        phadapt.case(123)


# -- models: the eager checks of a new MechanicalSystem, assumption A.4 ---------------------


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
        ({"constants": {"g": float("nan")}}, r"constant `g` is NaN or inf"),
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


# -- batches: Monte Carlo, samplers, results, compare ---------------------------------


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(n=True), "`n` must be a positive integer, got True"),
        (dict(t1=-1.0), r"`t1` must be after the start t0=0\.0, got t1=-1\.0"),
        (dict(num_save=3.5), r"`num_save` must be an integer >= 2, got 3\.5"),
        (dict(num_save=-3), "`num_save` must be an integer >= 2, got -3"),
        (dict(sampler="uniform"), "`sampler` must be a function sampler"),
        (dict(key=0), r"`key` must be a jax\.random\.key, got 0"),
        (dict(trajectories=5), "`trajectories` must be a sequence of member indices, got 5"),
    ],
)
def test_monte_carlo_names_the_bad_argument(paper_loop, kwargs, message):
    system, law = paper_loop
    args = {"n": 2, "t1": 0.2, "num_save": 3, "progress": False, **kwargs}
    with pytest.raises(ValueError, match=message):
        phadapt.monte_carlo(system, law, args.pop("n"), **args)


def test_monte_carlo_refuses_a_bad_spread_count_controller_or_times(paper_loop):
    system, adaptive = paper_loop
    with pytest.raises(ValueError, match="param_spread"):
        phadapt.UniformSampler(param_spread=1.5)
    with pytest.raises(ValueError, match="`n`"):
        phadapt.monte_carlo(system, adaptive, 0)
    with pytest.raises(ValueError, match="controller"):
        phadapt.monte_carlo(system, "adaptive", 4)
    with pytest.raises(ValueError, match="`ts`"):
        phadapt.monte_carlo(system, adaptive, 4, ts=[1.0, 2.0])


def test_samplers_refuse_what_they_would_draw_wrongly(paper_loop):
    system, law = paper_loop
    for build, message in (
        (lambda: phadapt.UniformSampler(q0_spread=[0.1, 0.2]), "`q0_spread` must be a number"),
        (lambda: phadapt.UniformSampler(velocity_spread="a"), "`velocity_spread` must be a n"),
        (lambda: phadapt.UniformSampler(p0_center=[np.nan, 0.0]), "`p0_center` must be finite"),
        # num_directions 0 divided by zero in the trace; an unknown velocity acted as "p".
        (
            lambda: RadialSampler(jnp.array([0.1]), 0, "p"),
            "`num_directions` must be a positive",
        ),
        (lambda: RadialSampler(jnp.array([0.1]), 2, "x"), '`velocity` must be "p" or "ybar"'),
        (lambda: RadialSampler(jnp.array([-0.1]), 2, "p"), "`radii` must be finite and >= 0"),
    ):
        with pytest.raises(ValueError, match=message):
            build()
    run = dict(t1=0.2, num_save=3, progress=False)
    # Members past the last radius repeated it (JAX clamps the index).
    radial = RadialSampler(jnp.array([0.1]), 2, "p")
    with pytest.raises(ValueError, match=r"n=4 members, but the RadialSampler has 2"):
        phadapt.monte_carlo(system, law, 4, sampler=radial, **run)
    wrong = phadapt.UniformSampler(p0_center=[0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match=r"`p0_center` must be one value per joint \(2,\)"):
        phadapt.monte_carlo(system, law, 2, sampler=wrong, **run)


def test_results_are_not_written_or_listed_wrongly(tmp_path, monkeypatch):
    """`save("")` wrote into the working folder; `max_listed=-1` listed all but one."""
    result = phadapt.MonteCarloResult(
        ts=np.zeros(2),
        metrics=None,
        trajectory_indices=np.zeros(0, int),
        trajectories=None,
        parameter_names=(),
        settle_tol=0.01,
        info={},
    )
    monkeypatch.chdir(tmp_path)
    for out in ("", None):
        with pytest.raises(ValueError, match="`out` must name a folder"):
            result.save(out)
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        save_results(result, tmp_path / "file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]
    with pytest.raises(ValueError, match="`max_listed` must be an integer >= 0, got -1"):
        summarize(result, -1)


def test_compare_refuses_a_string_and_an_unused_adaptation(paper):
    system = paper[0]
    with pytest.raises(ValueError, match=r"`names` must be a sequence of names.*'nominal'"):
        phadapt.default_controllers(system, names="nominal")
    with pytest.raises(ValueError, match="`controllers` must be a sequence or a name"):
        phadapt.compare(system, "nominal", n=1, t1=0.2, num_save=3)
    # With only non-adaptive laws the adaptation was ignored without a word.
    with pytest.raises(ValueError, match="`adaptation` must be an AbstractAdaptation"):
        phadapt.default_controllers(system, names=("nominal",), adaptation="projection")


# -- tuning -------------------------------------------------------------------------------


def test_tuning_cost_refuses_a_meaningless_cost():
    """A zero or negative horizon compiled the whole tune and then blamed the learning
    rate; a negative weight or spread gave a negative cost or a reversed interval."""
    for kwargs, message in (
        (dict(horizon=0.0), "`horizon` must be positive and finite, got 0.0"),
        (dict(horizon=-0.2), "`horizon` must be positive and finite, got -0.2"),
        (dict(horizon=np.nan), "`horizon` must be positive and finite, got nan"),
        (dict(control_weight=-1.0), "`control_weight` must be finite and >= 0, got -1.0"),
        (dict(q0_spread=-1.0), "`q0_spread` must be finite and >= 0, got -1.0"),
        (dict(p0="a"), "`p0` must be a number, got 'a'"),
    ):
        with pytest.raises(ValueError, match=message):
            phadapt.TuningCost(**kwargs)


def test_tune_and_its_helpers_name_the_bad_argument(paper_loop):
    system, law = paper_loop
    cost = phadapt.TuningCost(horizon=0.2)
    tiny = dict(train_batch=1, heldout_batch=1, cost=cost)
    for changes, message in (
        (dict(cost={"horizon": 0.2}), "`cost` must be a TuningCost, got dict"),
        (dict(key=1.5), r"`key` must be a jax\.random\.key, got 1\.5"),
        (dict(train_batch=0), "`train_batch` must be an integer >= 1, got 0"),
        (dict(parameterization="exp"), "`parameterization` must be one of"),
        (dict(options={"rtol": 1e-6}), "`options` must be a SolverOptions, got dict"),
        (dict(deployment="100 Hz"), "`deployment` must be a phadapt.Deployment or None"),
    ):
        with pytest.raises(ValueError, match=message):
            phadapt.TuningProblem(**{**tiny, **changes})
    run = dict(steps=1, problem=phadapt.TuningProblem(**tiny), progress=False)
    for changes, message in (
        (dict(problem=cost), "`problem` must be a phadapt.TuningProblem, got TuningCost"),
        (dict(optimizer="adam"), "`optimizer` must be an optax GradientTransformation"),
        (dict(callback=1), r"`callback` must be callable\(step, J\), got int"),
        (dict(learning_rate="a"), "`learning_rate` must be a number, got 'a'"),
    ):
        with pytest.raises(ValueError, match=message):
            phadapt.tune(system, law, **{**run, **changes})
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="`n` must be an integer >= 0, got -1"):
        phadapt.sample_initial_states(system, law, cost, -1, key)
    params = phadapt.PositiveGains.from_gains(law.gains)
    x0s = jnp.zeros((2, 11))
    states = r"`x0s` must be a batch of flat initial states, shape \(n, 11\) with n >= 1"
    with pytest.raises(ValueError, match=states + r".*got \(0, 11\)"):
        phadapt.batch_cost(params, system, law, x0s[:0], cost)  # was a ZeroDivisionError
    search = dict(problem=phadapt.TuningProblem(**tiny))
    for changes, message in (
        (dict(max_evals=0), "`max_evals` must be a positive integer, got 0"),
        (dict(max_seconds=-1.0), "`max_seconds` must be a positive number, got -1.0"),
        (dict(problem="tiny"), "`problem` must be a phadapt.TuningProblem, got str"),
    ):
        with pytest.raises(ValueError, match=message):
            phadapt.nelder_mead_tune(system, law, **{**search, **changes})
    with pytest.raises(TypeError, match="seed"):
        phadapt.cma_es_tune(system, law, seed=0, **search)
    with pytest.raises(ValueError, match="`horizon` must be positive and finite, got 0.0"):
        phadapt.error_envelope(system, law, law.gains, x0s, 0.0, num=3)
    with pytest.raises(ValueError, match="`num` must be an integer >= 2, got 1"):
        phadapt.error_envelope(system, law, law.gains, x0s, 0.2, num=1)


# -- tune: arguments, and failures named by their cause --------------------------------


@pytest.fixture(scope="module")
def case(paper_loop):
    """The paper's loop under the tuning tests' name for it."""
    return paper_loop


@pytest.mark.slow  # a few tuning steps, each compiled
def test_tune_arguments_and_messages(case):
    system, controller = case
    for bad in (dict(learning_rate=-0.5), dict(learning_rate=np.nan), dict(checkpoint_every=0)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            tune(system, controller, steps=1, **{**TUNE, **bad})
    # lr 1e6: the cause is the learning rate, not "kp must be positive definite".
    with pytest.raises(RuntimeError, match="finite range.*lower the learning rate"):
        tune(system, controller, steps=2, **{**TUNE, "learning_rate": 1e6})
    # A step budget too small for the horizon: advise max_steps, not the learning rate.
    short = {
        "problem": phadapt.TuningProblem(
            train_batch=2,
            heldout_batch=2,
            cost=TuningCost(horizon=1.0),
            options=phadapt.solver_options("tuning", max_steps=3),
        )
    }
    with pytest.raises(RuntimeError, match="MAX_STEPS_REACHED.*raise `max_steps`") as err:
        tune(system, controller, steps=1, **{**TUNE, **short})
    assert "learning rate" not in str(err.value)
    # Held-out failures are counted, the cost is None, never inf.
    result = tune(system, controller, steps=0, **{**TUNE, **short})
    assert result.heldout == {
        "initial": None,
        "failed_initial": 2,
        "final": None,
        "failed_final": 2,
    }


# -- robots -----------------------------------------------------------------------------


def test_robot_arguments_are_refused_before_the_model_is_built():
    pytest.importorskip("yourdfpy", reason="URDFs need the [robots] extra")
    urdf = robots.robot_path("panda_description/urdf/panda.urdf")
    fingers = {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}
    base = dict(tip_link="panda_link8")
    for kwargs, message in (
        # Both failed only after compiling the model, blaming `mass_matrix` or `potential`.
        (
            dict(locked_joints={**fingers, "panda_joint7": np.nan}),
            r"`locked_joints\['panda_joint7'\]` must be a finite number, got nan",
        ),
        (dict(locked_joints=fingers, gravity=(0.0, 0.0, np.nan)), "`gravity` must be 3 finite"),
        (dict(locked_joints=fingers, gravity=(0.0, -9.81)), "`gravity` must be 3 finite numb"),
        (dict(locked_joints=fingers, payload="box"), "`payload` must be a Payload"),
    ):
        with pytest.raises(ValueError, match=message):
            robots.load_robot(urdf, **base, **kwargs)
    payload = robots.Payload
    for build, message in (
        (lambda: payload("panda_link8", 1.0, com=(0.0, 0.0)), "`com` must be 3 finite numbers"),
        (lambda: payload("panda_link8", 1.0, com=(0, 0, np.nan)), "`com` must be 3 finite"),
        (lambda: payload("panda_link8", "1"), "`mass` must be a finite number >= 0, got '1'"),
        (
            lambda: payload("panda_link8", 1.0, inertia=(-1, 0, -1, 0, 0, -1)),
            "`inertia` must be positive semidefinite",
        ),
        (lambda: payload("panda_link8", 1.0, origin=np.eye(3)), "`origin` must be a finite 4"),
        (lambda: payload("", 1.0), "`frame` must be a non-empty string"),
    ):
        with pytest.raises(ValueError, match=message):
            build()


def test_identifiability_refuses_samples_it_cannot_read(paper):
    system = paper[0]
    names = system.parameter_names
    with pytest.raises(ValueError, match="The regressor has no rows"):
        robots.identifiability(np.zeros((0, 4)), names)  # was an IndexError
    with pytest.raises(ValueError, match="The regressor holds NaN or inf"):
        robots.identifiability(np.full((3, 2, 4), np.nan), names)  # was a LinAlgError
    with pytest.raises(ValueError, match=r"`parameter_names` must be distinct.*\['a'\]"):
        robots.identifiability(np.eye(2), ["a", "a"])
    with pytest.raises(ValueError, match="`rtol` must be a finite number >= 0, got nan"):
        robots.identifiability(np.eye(4), names, rtol=np.nan)  # rank 0, silently
    samples = np.zeros((3, 2))
    with pytest.raises(ValueError, match="must hold the same samples, got 3, 2 and 3"):
        robots.identifiable_parameters(system, samples, samples[:2], samples)


# -- analysis, paper, plots -------------------------------------------------------------


def test_excitation_paper_and_plots_name_the_bad_argument(paper, tmp_path, monkeypatch):
    system, gains, trajectory = paper
    ts = np.linspace(0.0, 0.2, 3)
    q = np.zeros((3, 2))
    with pytest.raises(ValueError, match=r"`q` must have shape \(len\(ts\), dof\) = \(3, 2\)"):
        phadapt.excitation(system, trajectory, gains, ts, q[:2], q, 0.1)
    with pytest.raises(ValueError, match="`ts` must be a uniform, increasing 1-D time grid"):
        phadapt.excitation(system, trajectory, gains, ts[::-1], q, q, 0.1)
    with pytest.raises(ValueError, match="`window` must be finite, got nan"):
        phadapt.excitation(system, trajectory, gains, ts, q, q, np.nan)
    scenarios = {"x": ("fast", 0.0, "difference", 0.0)}
    with pytest.raises(ValueError, match=r"the reference must be one of \['paper', 'slow'\]"):
        phadapt.paper.drift_study(1.0, scenarios=scenarios)  # was a KeyError
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="`out` must name a folder, got ''"):
        phadapt.paper.reproduce("", t1=0.2, num_save=3)  # wrote into the working folder
    assert list(tmp_path.iterdir()) == []
    solution = types.SimpleNamespace(parameter_names=system.parameter_names)
    with pytest.raises(ValueError, match=r"`real` must hold one value per parameter"):
        phadapt.plot.plot_estimates(solution, system)  # `system` for `system.real`


# -- the command line's arguments ------------------------------------------------------


@pytest.mark.parametrize("command", ["montecarlo", "tune", "compare"])
def test_seed_out_of_range_is_refused_by_the_parser(command, capsys):
    with pytest.raises(SystemExit) as refused:
        main([command, "--out", "x", "--seed", "99999999999999999999999"])
    assert refused.value.code == 2
    assert "--seed: must lie in" in capsys.readouterr().err


def test_compare_num_save_one_is_a_clear_error(tmp_path, capsys):
    assert main(["compare", "--out", str(tmp_path / "c"), "--num-save", "1"]) == 2
    assert "--num-save must be at least 2" in capsys.readouterr().err


# -- what stays valid -------------------------------------------------------------------


def test_edge_values_that_are_valid_are_still_accepted():
    """Zero spreads, widths, leakage and weights, broadcast scalars, infinite torque limits
    and NumPy integers are legitimate input, not refused by the checks above."""
    phadapt.UniformSampler(q0_spread=0.0, param_spread=0.0, velocity_spread=0.0)
    phadapt.UniformSampler(p0_center=[0.1])  # broadcast to every joint
    phadapt.Sinusoid([1.0, 1.0], frequency=2.0, phase=[0.0], offset=[0.1, 0.2])
    phadapt.DeadZone(0.0)
    phadapt.SigmaModification(0.0, prior=np.zeros(4))
    phadapt.Sensor(q_noise=[0.0, 1e-3], encoder_counts=np.int64(4096))
    phadapt.Actuator(torque_limit=np.array([np.inf, 1.0]))
    phadapt.Disturbance("constant", [-0.5, 0.5])
    phadapt.TuningCost(control_weight=0.0, q0_spread=0.0, p0=-1.0)
    phadapt.solver_options("tuning", max_steps=np.int64(5))
    phadapt.Gains.diagonal(20.0, 10.0, jnp.ones(4))
    RadialSampler(jnp.array([0.0, 0.1]), 2, "ybar")
    robots.Payload("panda_link8", 0.0, inertia=np.zeros(6))
    robots.Payload("panda_link8", np.float32(1.5), com=np.array([0.0, 0.0, 0.05]))
    robots.identifiability(np.zeros((3, 4)), ["a", "b", "c", "d"], rtol=0.0)


def test_a_fractional_joint_count_is_refused():
    """``case("panda", joints=2.5)`` raised a TypeError deep in the catalog."""
    with pytest.raises(ValueError, match=r"`k` \(the joints kept moving\) must be an integer"):
        robots.robot_spec("panda", 2.5)
    with pytest.raises(ValueError, match=r"panda has 7 joints; cannot keep 9"):
        robots.robot_spec("panda", 9)
