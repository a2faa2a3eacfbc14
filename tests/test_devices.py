"""One XLA host device per core by default, unless the user chose (phadapt/_config.py).

Each case runs in a fresh interpreter: the device count is fixed when JAX's backend starts.
"""

import json
import os
import subprocess
import sys

import pytest

from phadapt._devices import cpu_cores

SCRIPT = "import phadapt, jax; print(len(jax.devices()))"


def _devices(env_changes: dict, script: str = SCRIPT) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "PHADAPT_CPU_DEVICES")}
    env.update(env_changes)
    proc = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip().splitlines()[-1]


@pytest.mark.slow
def test_default_is_one_device_per_core():
    assert _devices({}) == str(cpu_cores())


@pytest.mark.slow
def test_import_turns_off_the_eigen_pool_unless_chosen():
    script = "import os, phadapt; print(os.environ['XLA_FLAGS'])"
    assert _devices({}, script) == "--xla_cpu_multi_thread_eigen=false"
    chosen = "--xla_cpu_multi_thread_eigen=true"
    assert _devices({"XLA_FLAGS": chosen}, script) == chosen


@pytest.mark.slow
def test_the_users_choice_wins():
    assert _devices({"XLA_FLAGS": "--xla_force_host_platform_device_count=3"}) == "3"
    assert _devices({"PHADAPT_CPU_DEVICES": "3"}) == "3"
    assert _devices({"PHADAPT_CPU_DEVICES": "0"}) == "1"  # JAX's own default
    chosen = "import jax; jax.config.update('jax_num_cpu_devices', 3); " + SCRIPT
    assert _devices({}, chosen) == "3"


@pytest.mark.slow
def test_import_leaves_the_choice_open():
    """Importing phadapt starts no JAX computation, so the count can still be chosen."""
    script = (
        "import phadapt\n"
        "from jax._src import xla_bridge\n"
        "assert not xla_bridge._backends, 'import phadapt started the backend'\n"
        "phadapt.use_cpu_devices(3)\n"
        "import jax; print(len(jax.devices()))"
    )
    assert _devices({}, script) == "3"


@pytest.mark.slow
def test_the_command_lines_device_count_is_used(tmp_path):
    args = ["montecarlo", "--out", str(tmp_path), "--n", "3", "--chunk", "3", "--t1", "0.5"]
    args += ["--num-save", "6", "--compare-n", "0", "--no-progress", "--devices", "3"]
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "PHADAPT_CPU_DEVICES")}
    env["PHADAPT_CACHE_DIR"] = ""
    proc = subprocess.run(
        [sys.executable, "-m", "phadapt", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert "cannot change" not in proc.stderr
    assert json.loads((tmp_path / "summary.json").read_text())["devices"] == 3


@pytest.mark.slow
def test_too_late_is_a_warning_not_a_silent_change():
    script = (
        "import jax, warnings; jax.devices()\n"
        "import phadapt\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    print(phadapt.use_cpu_devices(len(jax.devices()) + 1), len(w))"
    )
    assert _devices({"PHADAPT_CPU_DEVICES": "0"}, script) == "None 1"


def test_bad_counts_are_refused(monkeypatch):
    import phadapt
    from phadapt import _config, _devices

    with pytest.raises(ValueError, match="positive integer"):
        phadapt.use_cpu_devices(0)
    monkeypatch.setenv(_devices.ENV_VAR, "many")
    with pytest.raises(ValueError, match="must be an integer"):
        _config.configure_process()


@pytest.mark.slow
def test_import_configures_the_process_and_loads_no_command_line():
    """``import phadapt`` sets float64 and leaves `phadapt.cli` unloaded until it is used
    (``phadapt.cli`` then imports on first access)."""
    script = (
        "import sys, jax, phadapt\n"
        "print(jax.config.jax_enable_x64, 'phadapt.cli' in sys.modules, end=' ')\n"
        "phadapt.cli.main\n"
        "print('phadapt.cli' in sys.modules)"
    )
    assert _devices({}, script) == "True False True"
    assert _devices({"PHADAPT_ENABLE_X64": "0"}, script) == "False False True"
