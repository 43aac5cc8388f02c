"""Strict JAX settings for every test.

* 2 host CPU devices, so that sharding tests see more than one device;
* rank promotion raises: an accidental broadcast between a (n,) and a (n, 1) is an error;
* no persistent compilation cache in the test process: with it, writing the tiny sweep's
  executable to .jax_cache/ (``LoadedExecutable.serialize``, jaxlib 0.10.2) crashed the
  whole run (SIGABRT, then SIGSEGV: 2 of 2 fresh-clone CI runs on 2026-12-17, at
  tests/test_sweep.py's first sweep, after every earlier file's programs; that file alone
  passed). The CLI subprocesses of the tests still share .jax_cache/ among themselves.
x64 stays off by default: the library's hot path is float32. Tests that compare against a
float64 reference (centralized Newton, IPOPT, finite differences) enable it locally with
``jax.enable_x64(True)`` and say why.
"""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")


def pytest_collection_modifyitems(config, items):
    """tests/test_sweep.py first. In the whole suite's process, XLA's CPU compiler (jaxlib
    0.10.2) crashed compiling the tiny sweep's program after the other files had run (3 of 3
    fresh-clone CI runs on 2026-12-17: SIGABRT and SIGSEGV in the persistent cache's
    serialisation, then SIGSEGV in the compile itself with that cache off); the file alone, in
    a fresh process, passes. Root cause not isolated."""
    items.sort(key=lambda item: 0 if item.path.name == "test_sweep.py" else 1)
