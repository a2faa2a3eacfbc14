import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

import phadapt  # noqa: E402


@pytest.fixture(scope="session")
def paper():
    """The paper's 2R arm, gains and trajectory (Sec. IV)."""
    system = phadapt.planar_2r()
    return system, phadapt.paper_gains(), phadapt.paper_trajectory()
