"""Runtime settings of SEA Lab, defined once: defaults, the environment variables that
override them, and the paths of the checkout or the installed package.

Every command takes its defaults from here (``sealab serve``, ``sealab control``, the
recorder, the benchmarks), so an environment variable means the same everywhere:

=========================  ===================================================  ===========
variable                   what                                                 default
=========================  ===================================================  ===========
``SEALAB_SHM``             shared-memory segment name                           ``sealab``
``SEALAB_RECORDINGS``      folder of the recordings                             see below
``SEALAB_TOKEN``           API token (required when binding beyond loopback)    none
``SEALAB_SPIN_US``         busy-wait before each deadline, µs                   100
``SEALAB_CPU_LATENCY_US``  CPU idle-exit latency limit while the loop runs, µs  0 (``off``)
``SEALAB_SHM_CLEANUP_PREFIX``  only segments with this prefix are cleaned up    none
=========================  ===================================================  ===========

Recordings go to ``recordings/`` of the checkout, or of the current folder when SEA Lab
runs from an installed wheel.  This module imports nothing of the project but
``control_core.params`` (the tick rate), so every layer may import it.
"""

from __future__ import annotations

import os
from pathlib import Path

from control_core.params import DEFAULT_TICK_RATE_HZ

__all__ = [
    "CHECKOUT", "DEFAULT_SHM_NAME", "DEFAULT_SPIN_US", "DEFAULT_TICK_RATE_HZ", "ENV_CPU_LATENCY_US",
    "ENV_RECORDINGS", "ENV_SHM", "ENV_SHM_CLEANUP_PREFIX", "ENV_SPIN_US", "ENV_TOKEN", "PACKAGE_ROOT",
    "cpu_latency_us_default", "recordings_dir", "shm_name", "spin_us_default", "token", "web_dir",
]

PACKAGE_ROOT: Path = Path(__file__).resolve().parent.parent
"""The folder that holds ``server/``, ``hardware/`` and ``control_core/``."""

CHECKOUT: Path | None = PACKAGE_ROOT if (PACKAGE_ROOT / "pyproject.toml").is_file() else None
"""The source checkout SEA Lab runs from, or None when it runs from an installed wheel."""

DEFAULT_SHM_NAME = "sealab"
DEFAULT_SPIN_US = 100.0

ENV_SHM = "SEALAB_SHM"
ENV_RECORDINGS = "SEALAB_RECORDINGS"
ENV_TOKEN = "SEALAB_TOKEN"
ENV_SPIN_US = "SEALAB_SPIN_US"
ENV_CPU_LATENCY_US = "SEALAB_CPU_LATENCY_US"
ENV_SHM_CLEANUP_PREFIX = "SEALAB_SHM_CLEANUP_PREFIX"


def shm_name() -> str:
    """The segment name: ``SEALAB_SHM`` or ``sealab``."""
    return os.environ.get(ENV_SHM) or DEFAULT_SHM_NAME


def recordings_dir() -> Path:
    """``SEALAB_RECORDINGS``, else ``recordings/`` of the checkout (or of the current folder
    for an installed wheel)."""
    env = os.environ.get(ENV_RECORDINGS)
    if env:
        return Path(env)
    return (CHECKOUT or Path.cwd()) / "recordings"


def token() -> str | None:
    """``SEALAB_TOKEN`` (None if unset or empty)."""
    return os.environ.get(ENV_TOKEN) or None


def spin_us_default() -> float:
    """``SEALAB_SPIN_US`` or :data:`DEFAULT_SPIN_US`, µs."""
    return float(os.environ.get(ENV_SPIN_US, DEFAULT_SPIN_US))


def cpu_latency_us_default() -> str:
    """``SEALAB_CPU_LATENCY_US`` or ``"0"`` (µs, or ``"off"``)."""
    return os.environ.get(ENV_CPU_LATENCY_US, "0")


def web_dir() -> Path:
    """The browser panel: ``web/`` of the checkout, or the copy the wheel carries
    (``server/_panel``, with uPlot under ``vendor/uplot``)."""
    if CHECKOUT is not None and (CHECKOUT / "web").is_dir():
        return CHECKOUT / "web"
    return Path(__file__).resolve().parent / "_panel"
