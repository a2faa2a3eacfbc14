import os
import pathlib

# Subprocesses and notebook kernels import the same phadapt as the tests (this checkout).
_ROOT = str(pathlib.Path(__file__).resolve().parents[1])
os.environ["PYTHONPATH"] = os.pathsep.join(
    p for p in (_ROOT, os.environ.get("PYTHONPATH", "")) if p
)

# Twice, on an oversubscribed 2-core machine, XLA:CPU stalled for good on a freshly
# compiled batch (README, Monte Carlo); these flags avoided it in every later run. They
# must be set before jax starts its backend; subprocesses and notebook kernels inherit them.
os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false --xla_cpu_parallel_codegen_split_count=1"
)

# The command line keeps compiled programs in a persistent cache; the tests do not.
os.environ.setdefault("PHADAPT_CACHE_DIR", "")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

import phadapt  # noqa: E402


@pytest.fixture(scope="session")
def paper():
    """The paper's 2R arm, gains and trajectory (Sec. IV), built once per worker."""
    system = phadapt.planar_2r()
    return system, phadapt.paper_gains(), phadapt.paper_trajectory()


@pytest.fixture(scope="session")
def paper_loop(paper):
    """The paper's closed loop: the 2R arm and its adaptive law (AdaptivePH, Sec. IV)."""
    system, gains, trajectory = paper
    return system, phadapt.AdaptivePH(system, trajectory, gains)
