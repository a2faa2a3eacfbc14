"""The models: the paper's 2R arm against the hand-derived formulas of METHOD.md, and the
other built-in models (vertical 2R, k-link chain, pendulum) against hand formulas and
finite differences."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import dmass_dq2_2r, input_2r, mass_2r, regressor_2r

import phadapt

# -- the paper's 2R arm, term by term (eq. (41), (31), (30)) ------------------------

_rng42 = np.random.default_rng(42)
POINTS = [
    (_rng42.uniform(-np.pi, np.pi, 2), _rng42.normal(size=2), _rng42.uniform(0, 40))
    for _ in range(10)
]


@pytest.mark.parametrize("q, y, t", POINTS)
def test_mass_matrix_matches_eq41(paper, q, y, t):
    system, _, _ = paper
    for theta in (system.nominal, system.real):
        m = system.mass(jnp.asarray(q), theta)
        np.testing.assert_allclose(m, mass_2r(q, theta[0], theta[1]), rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("q, y, t", POINTS)
def test_regressor_matches_eq31(paper, q, y, t):
    system, gains, trajectory = paper
    delta = phadapt.regressor(system, trajectory, gains, t, jnp.asarray(q), jnp.asarray(y))
    w, a = np.cos([t, t]), -np.sin([t, t])
    np.testing.assert_allclose(delta, regressor_2r(q, y, w, a), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("q, y, t", POINTS[:4])
def test_tracking_input_matches_eq30(paper, q, y, t):
    system, gains, trajectory = paper
    kp, kd = np.asarray(gains.kp), np.asarray(gains.kd)
    for theta in (system.nominal, system.real):
        u = phadapt.tracking_input(
            system, theta, trajectory, gains, t, jnp.asarray(q), jnp.asarray(y)
        )
        np.testing.assert_allclose(
            u, input_2r(np.asarray(theta), q, y, t, kp, kd), rtol=1e-12, atol=1e-12
        )


def test_hamiltonian_gradient_matches_autodiff_of_h(paper):
    """The fixed-velocity identity for dH/dq equals jax.grad of H through the solve."""
    system, _, _ = paper
    q, p = jnp.array([0.3, -1.1]), jnp.array([0.7, 0.2])
    theta = system.real
    qdot = system.velocity(q, p, theta)
    direct = jax.grad(system.hamiltonian, argnums=0)(q, p, theta)
    np.testing.assert_allclose(
        system.hamiltonian_gradient_q(q, qdot, theta), direct, rtol=1e-13
    )
    hand = np.array([0.0, -0.5 * qdot @ dmass_dq2_2r(np.asarray(q), 1.0) @ qdot])
    np.testing.assert_allclose(direct, hand, rtol=1e-13, atol=1e-15)


def test_trajectory_derivatives_of_sinusoid():
    trajectory = phadapt.Sinusoid(amplitude=(1.0, 0.5), frequency=(1.0, 2.0))
    qd, qd1, qd2 = trajectory.derivatives(0.7)
    np.testing.assert_allclose(qd, [np.sin(0.7), 0.5 * np.sin(1.4)], rtol=1e-15)
    np.testing.assert_allclose(qd1, [np.cos(0.7), np.cos(1.4)], rtol=1e-15)
    np.testing.assert_allclose(qd2, [-np.sin(0.7), -2 * np.sin(1.4)], rtol=1e-15)


def test_function_trajectory_is_differentiated():
    trajectory = phadapt.FunctionTrajectory(lambda t: jnp.stack([t**3, jnp.exp(t)]))
    _, qd1, qd2 = trajectory.derivatives(2.0)
    np.testing.assert_allclose(qd1, [12.0, np.exp(2.0)], rtol=1e-14)
    np.testing.assert_allclose(qd2, [12.0, np.exp(2.0)], rtol=1e-14)


# -- the other built-in models ---------------------------------------------------------

G = 9.81
rng = np.random.default_rng(7)

MODELS = {
    "planar_2r": phadapt.planar_2r,
    "vertical_2r": phadapt.vertical_2r,
    "chain_1": lambda: phadapt.planar_chain(1, gravity=G),
    "chain_3": lambda: phadapt.planar_chain(3, gravity=G),
    "chain_5": lambda: phadapt.planar_chain(5),
    "pendulum": phadapt.pendulum,
}
# chain_5 only in the (cheap) mass-matrix test: compiling its regressors is slow; chain_3's
# are in the slow tier, the other models' in the fast one.
FD_MODELS = [
    pytest.param(name, marks=[pytest.mark.slow] * (name == "chain_3"))
    for name in MODELS
    if name != "chain_5"
]


# -- finite-difference references (numpy, no autodiff) ---------------------------------


# Compiled once per model: eager evaluation of the chain's autodiff-built M is slow.
_regressor = eqx.filter_jit(phadapt.regressor)
_sl_regressor = eqx.filter_jit(phadapt.slotine_li_regressor)


class Reference:
    """Eq. (30) and the Slotine-Li torque with every derivative by central differences
    of the user's M and V (jitted evaluation only, no autodiff)."""

    def __init__(self, system, h=1e-6):
        self.k, self.h = system.dof, h
        self._mass = jax.jit(lambda q, th: system.mass(q, th))
        self._damping = jax.jit(lambda q, y, th: system.damping_matrix(q, y, th))
        self._potential = jax.jit(lambda q, th: system.potential(q, system.params(th)))

    def mass(self, q, th):
        return np.asarray(self._mass(jnp.asarray(q), jnp.asarray(th)))

    def damping(self, q, y, th):
        return np.asarray(self._damping(jnp.asarray(q), jnp.asarray(y), jnp.asarray(th)))

    def _shifts(self):
        return np.eye(self.k) * self.h

    def dmass(self, q, th):
        """``dm[:, :, n] = dM/dq_n``."""
        return np.stack(
            [
                (self.mass(q + e, th) - self.mass(q - e, th)) / (2 * self.h)
                for e in self._shifts()
            ],
            axis=2,
        )

    def rho(self, q, th):
        pot = self._potential
        return np.array(
            [
                float(
                    pot(jnp.asarray(q + e), jnp.asarray(th))
                    - pot(jnp.asarray(q - e), jnp.asarray(th))
                )
                / (2 * self.h)
                for e in self._shifts()
            ]
        )

    def input_30(self, th, q, y, w, a):
        """Eq. (30) without the PD terms; ``J(M v)[:, j] = dM/dq_j v``."""
        dm = self.dmass(q, th)
        jw, jy = np.einsum("ijn,j->in", dm, w), np.einsum("ijn,j->in", dm, y)
        return (
            self.mass(q, th) @ a
            - (0.5 * jw.T - 0.5 * jw - 0.5 * jy - self.damping(q, y, th)) @ w
            + self.rho(q, th)
        )

    def slotine_li_torque(self, th, q, y, qr1, qr2):
        """M q_r'' + C q_r' + D q_r' + rho with Christoffel symbols
        Gamma_ijn = 1/2 (dM_ij/dq_n + dM_in/dq_j - dM_jn/dq_i)."""
        dm = self.dmass(q, th)
        gamma = 0.5 * (dm + dm.transpose(0, 2, 1) - dm.transpose(2, 1, 0))
        return (
            self.mass(q, th) @ qr2
            + np.einsum("ijn,n,j->i", gamma, y, qr1)
            + self.damping(q, y, th) @ qr1
            + self.rho(q, th)
        )


def _fd_parameter_jacobian(fn, theta, h=0.5):
    # The inputs are affine in theta, so a central difference of any size is exact.
    cols = []
    for i in range(theta.size):
        e = np.zeros(theta.size)
        e[i] = h
        cols.append((fn(theta + e) - fn(theta - e)) / (2 * h))
    return np.stack(cols, axis=1)


def _point(k):
    q, y = rng.uniform(-np.pi, np.pi, k), rng.normal(size=k)
    return q, y, float(rng.uniform(0.0, 40.0))


def _trajectory(k):
    return phadapt.Sinusoid(np.linspace(1.0, 0.5, k), np.linspace(1.0, 1.7, k))


def _gains(system):
    k, m = system.dof, system.num_parameters
    return phadapt.Gains.diagonal(np.full(k, 20.0), np.full(k, 10.0), np.full(m, 3.0))


# -- M(q) symmetric positive definite; regressors by finite differences -----------------


@pytest.mark.parametrize("name", MODELS)
def test_mass_matrix_symmetric_positive_definite(name):
    system = MODELS[name]()
    k = system.dof
    mass_of = Reference(system).mass
    for _ in range(10):
        q = rng.uniform(-np.pi, np.pi, k)
        # Any positive parameter values, not only the nominal and real ones.
        theta = rng.uniform(0.2, 3.0, system.num_parameters)
        for th in (system.nominal, system.real, theta):
            mass = mass_of(q, th)
            np.testing.assert_allclose(mass, mass.T, rtol=0, atol=1e-13)
            assert np.linalg.eigvalsh(mass)[0] > 1e-6


@pytest.mark.parametrize("name", FD_MODELS)
def test_regressor_31_matches_finite_differences(name):
    system = MODELS[name]()
    k = system.dof
    trajectory, gains = _trajectory(k), _gains(system)
    fd = Reference(system)
    for _ in range(3):
        q, y, t = _point(k)
        _, w, a = (np.asarray(v) for v in trajectory.derivatives(t))
        delta = _regressor(system, trajectory, gains, t, jnp.asarray(q), jnp.asarray(y))
        ref = _fd_parameter_jacobian(
            lambda th, q=q, y=y, w=w, a=a: fd.input_30(th, q, y, w, a),
            np.asarray(system.nominal),
        )
        np.testing.assert_allclose(delta, ref, rtol=1e-6, atol=1e-6 * (1 + np.abs(ref).max()))


@pytest.mark.parametrize("name", FD_MODELS)
def test_slotine_li_regressor_matches_finite_differences(name):
    system = MODELS[name]()
    k = system.dof
    trajectory, gains = _trajectory(k), _gains(system)
    lam = np.linalg.solve(np.asarray(gains.kd), np.asarray(gains.kp))
    fd = Reference(system)
    for _ in range(3):
        q, y, t = _point(k)
        qd, w, a = (np.asarray(v) for v in trajectory.derivatives(t))
        qr1, qr2 = w - lam @ (q - qd), a - lam @ (y - w)

        def torque(th, q=q, y=y, qr1=qr1, qr2=qr2):
            return fd.slotine_li_torque(th, q, y, qr1, qr2)

        big_y = _sl_regressor(system, trajectory, gains, t, jnp.asarray(q), jnp.asarray(y))
        ref = _fd_parameter_jacobian(torque, np.asarray(system.nominal))
        np.testing.assert_allclose(big_y, ref, rtol=1e-6, atol=1e-6 * (1 + np.abs(ref).max()))


# -- hand formulas ---------------------------------------------------------------------


def _gravity_columns_2r(q):
    """d rho / d(m1, m2) for V = g [m1 sin q1 + m2 (sin q1 + sin(q1 + q2))], links of 1."""
    c1, c12 = np.cos(q[0]), np.cos(q[0] + q[1])
    return G * np.array([[c1, c1 + c12], [0.0, c12]])


def test_vertical_2r_regressor_is_planar_plus_gravity(paper):
    _, gains, trajectory = paper
    system = phadapt.vertical_2r()
    for _ in range(5):
        q, y, t = _point(2)
        delta = _regressor(system, trajectory, gains, t, jnp.asarray(q), jnp.asarray(y))
        ref = regressor_2r(q, y, np.cos([t, t]), -np.sin([t, t]))
        ref[:, :2] += _gravity_columns_2r(q)
        np.testing.assert_allclose(delta, ref, rtol=1e-12, atol=1e-12)


def _chain_mass_by_hand(q, m, inertia, lengths, radii):
    """M = sum_i m_i J_i^T J_i + I_i w_i w_i^T with J_i written out in trig sums."""
    k = q.size
    phi = np.cumsum(q)
    de = np.stack([-np.sin(phi), np.cos(phi)], axis=1)  # d e(phi_j) / d phi_j
    mass = np.zeros((k, k))
    for i in range(k):
        jac = np.zeros((2, k))
        for n in range(i + 1):  # q_n moves every phi_j with j >= n
            jac[:, n] = sum(lengths[j] * de[j] for j in range(n, i)) + radii[i] * de[i]
        w = (np.arange(k) <= i).astype(float)
        mass += m[i] * jac.T @ jac + inertia[i] * np.outer(w, w)
    return mass


@pytest.mark.parametrize("k", [1, 3, 4])
def test_chain_mass_matrix_matches_hand_jacobians(k):
    lengths, radii = rng.uniform(0.5, 1.5, k), rng.uniform(0.2, 0.8, k)
    inertia = rng.uniform(0.1, 0.5, k)
    constants = {f"l{i + 1}": lengths[i] for i in range(k - 1)}
    constants |= {f"r{i + 1}": radii[i] for i in range(k)}
    constants |= {f"I{i + 1}": inertia[i] for i in range(k)}
    system = phadapt.planar_chain(k, constants=constants)
    for _ in range(5):
        q = rng.uniform(-np.pi, np.pi, k)
        theta = rng.uniform(0.5, 2.0, 2 * k)
        mass = system.mass(jnp.asarray(q), jnp.asarray(theta))
        ref = _chain_mass_by_hand(q, theta[:k], inertia, lengths, radii)
        np.testing.assert_allclose(mass, ref, rtol=1e-12, atol=1e-12)


def test_chain_with_two_links_is_the_paper_arm(paper):
    arm, gains, trajectory = paper
    chain = phadapt.planar_chain(2)
    assert chain.parameter_names == arm.parameter_names
    np.testing.assert_array_equal(chain.nominal, arm.nominal)
    np.testing.assert_array_equal(chain.real, arm.real)
    vertical, chain_g = phadapt.vertical_2r(), phadapt.planar_chain(2, gravity=G)
    for _ in range(5):
        q, y, t = _point(2)
        q_, y_ = jnp.asarray(q), jnp.asarray(y)
        for th in (arm.nominal, arm.real):
            np.testing.assert_allclose(
                chain.mass(q_, th), mass_2r(q, th[0], th[1]), rtol=1e-14, atol=1e-14
            )
            np.testing.assert_allclose(
                chain_g.rho(q_, th), vertical.rho(q_, th), rtol=1e-13, atol=1e-13
            )
            np.testing.assert_allclose(
                chain.damping_matrix(q_, y_, th), arm.damping_matrix(q_, y_, th), rtol=0
            )
        # Hence the same regressor (31) and the same closed loop.
        np.testing.assert_allclose(
            _regressor(chain, trajectory, gains, t, q_, y_),
            _regressor(arm, trajectory, gains, t, q_, y_),
            rtol=1e-13,
            atol=1e-13,
        )


def test_chain_satisfies_a4_and_refuses_an_uncertain_length():
    phadapt.check_affine(phadapt.planar_chain(2, gravity=G))
    uncertain = {"m1": (1.2, 1.0), "m2": (1.2, 1.0), "r2": (0.9, 1.0)}
    bad = phadapt.planar_chain(2, uncertain=uncertain, constants={"d1": 1.0, "d2": 1.0})
    with pytest.raises(ValueError, match=r"not affine .*'r2'"):
        phadapt.check_affine(bad)


def test_a4_by_structure_proves_affine_terms_only():
    """`affine_by_structure` follows each operation on the parameters as a polynomial
    degree: it proves A.4 for the built-in models (and the Hessians agree), proves
    nothing for terms that are not affine (the Hessians then refuse them), nor for an
    affine term written through a product of parameters (the Hessians then pass it)."""
    from phadapt._systems._affine import _degrees, affine_by_structure, check_by_hessians

    def degree(f):
        closed = jax.make_jaxpr(f)(jnp.zeros(2), jnp.zeros(2))
        return _degrees(closed.jaxpr, [0, 1])[0]

    assert degree(lambda q, t: jnp.cos(q) @ t + jnp.sin(q[0]) * t[1] / jnp.cos(q[1])) == 1
    assert degree(lambda q, t: jnp.where(q[0] > 0, t[0], 2.0 * t[1] + 1.0)) == 1
    assert degree(lambda q, t: jax.jit(lambda a: jnp.stack([a, a]) * q)(t).sum()) == 1
    assert degree(lambda q, t: t[0] * t[1]) == 2
    assert degree(lambda q, t: t[0] ** 2 + t[1]) == 2
    for nonlinear in (
        lambda q, t: 1.0 / t[0],
        lambda q, t: jnp.sin(t[0]),
        lambda q, t: jnp.abs(t[0]),
        lambda q, t: jnp.where(t[0] > 0, q[0], 1.0),
        lambda q, t: jax.lax.fori_loop(0, 2, lambda i, a: a + t[0], 0.0),
    ):
        assert degree(nonlinear) == np.inf
    for system in (
        phadapt.planar_2r(),
        phadapt.vertical_2r(),
        phadapt.pendulum(),
        phadapt.planar_chain(3, gravity=G),
    ):
        assert affine_by_structure(system)
        check_by_hessians(system)
    uncertain = {"m1": (1.2, 1.0), "m2": (1.2, 1.0), "r2": (0.9, 1.0)}
    bad = phadapt.planar_chain(2, uncertain=uncertain, constants={"d1": 1.0, "d2": 1.0})
    assert not affine_by_structure(bad)
    written_as_product = phadapt.MechanicalSystem(
        lambda q, p: jnp.reshape((p["a"] + 1.0) ** 2 - p["a"] ** 2 + 1.0, (1, 1)),
        dof=1,
        uncertain={"a": (1.0, 1.2)},
    )
    assert not affine_by_structure(written_as_product)
    phadapt.check_affine(written_as_product)


def test_pendulum_by_hand():
    system = phadapt.pendulum()
    trajectory = phadapt.Sinusoid([0.5], [1.3])
    gains = phadapt.Gains.diagonal([5.0], [2.0], [1.0, 1.0])
    length = 0.5
    for _ in range(5):
        q, y, t = _point(1)
        _, w, a = (np.asarray(v) for v in trajectory.derivatives(t))
        delta = _regressor(system, trajectory, gains, t, jnp.asarray(q), jnp.asarray(y))
        ref = np.array([[length**2 * a[0] + G * length * np.sin(q[0]), w[0]]])
        np.testing.assert_allclose(delta, ref, rtol=1e-12, atol=1e-12)


def test_chain_rejects_bad_k():
    with pytest.raises(ValueError, match="positive int"):
        phadapt.planar_chain(0)
    with pytest.raises(ValueError, match="needs values"):
        phadapt.planar_chain(2, uncertain={"m1": (1.0, 1.0)})


# -- energy balance (38) with gravity --------------------------------------------------


def test_vertical_arm_energy_balance_eq38(paper):
    _, gains, trajectory = paper
    system = phadapt.vertical_2r()
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    sol = phadapt.simulate(system, controller, q0=[0.4, -0.3], p0=[0.2, 0.1], t1=20.0)
    scale = float(np.max(sol.dissipation))
    assert scale > 1.0
    # Gravity is in the loop: rho(q) is a large part of the input.
    rho = np.stack([np.asarray(system.rho(q, system.real)) for q in sol.q[::40]])
    assert np.max(np.abs(rho)) > 10.0
    assert np.max(np.abs(sol.energy_residual)) <= 1e-8 * scale
    assert np.all(np.diff(np.asarray(sol.lyapunov)) <= 1e-10)
    assert float(sol.lyapunov[-1]) < 0.5 * float(sol.lyapunov[0])


@pytest.mark.parametrize("k", [5, pytest.param(8, marks=pytest.mark.slow)])
def test_large_spd_solve_without_lapack(k):
    """`solve_spd` beyond the unrolled size (`_cholesky_solve`, loops instead of
    LAPACK) against numpy, in value, under vmap and in a symmetric direction's gradient."""
    from phadapt._systems import solve_spd

    rng = np.random.default_rng(k)
    a = rng.normal(size=(3, k, k))
    a = jnp.asarray(a @ np.swapaxes(a, 1, 2) + k * np.eye(k))
    b = jnp.asarray(rng.normal(size=(3, k)))
    np.testing.assert_allclose(
        jax.vmap(solve_spd)(a, b), np.linalg.solve(a, b[..., None])[..., 0], rtol=1e-12
    )
    sym = jnp.asarray(rng.normal(size=(k, k)))
    sym = sym + sym.T

    def norm2(fn, t):
        return jnp.sum(fn(a[0] + t * sym, b[0]) ** 2)

    np.testing.assert_allclose(
        jax.grad(lambda t: norm2(solve_spd, t))(0.0),
        jax.grad(lambda t: norm2(jnp.linalg.solve, t))(0.0),
        rtol=1e-10,
    )
    jaxpr = str(jax.make_jaxpr(jax.vmap(solve_spd))(a, b))
    assert "lu" not in jaxpr.split() and "triangular_solve" not in jaxpr


def test_affine_check_runs_once_per_system(monkeypatch):
    """Every adaptive law runs A.4 when built; for the same system (same functions and
    parameter values) the check is not repeated, and a changed system is checked again."""
    import phadapt._systems._affine as affine

    calls = []
    original = affine.affine_by_structure
    monkeypatch.setattr(
        affine, "affine_by_structure", lambda *a, **k: calls.append(1) or original(*a, **k)
    )
    monkeypatch.setattr(affine, "_PASSED", type(affine._PASSED)(64))
    system = phadapt.planar_2r()
    gains, trajectory = phadapt.paper_gains(), phadapt.paper_trajectory()
    phadapt.AdaptivePH(system, trajectory, gains)
    phadapt.SlotineLi(system, trajectory, gains)
    phadapt.AdaptivePH(phadapt.planar_2r(), trajectory, gains)
    assert len(calls) == 1
    phadapt.AdaptivePH(system.with_real(system.real * 1.1), trajectory, gains)
    assert len(calls) == 2


@pytest.mark.parametrize(
    "build",
    [phadapt.planar_2r, phadapt.vertical_2r, phadapt.pendulum, lambda: phadapt.planar_chain(3)],
    ids=["planar_2r", "vertical_2r", "pendulum", "planar_chain"],
)
def test_a_second_build_reuses_what_the_first_compiled(build):
    """Two builds of a built-in model have equal static parts (the same functions), so a
    program traced for the first serves the second: no new trace, no new compile."""
    first, second = build(), build()
    assert jax.tree_util.tree_structure(first) == jax.tree_util.tree_structure(second)
    traces = []

    @eqx.filter_jit
    def energy(system):
        traces.append(None)
        return system.potential(jnp.zeros(system.dof), system.params(system.real))

    energy(first)
    energy(second)
    assert len(traces) == 1
