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

import pytest

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")


def _map_count() -> int:
    try:
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)
    except OSError:  # not Linux
        return 0


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs(request):
    """Drop JAX's compiled programs after each test file. Every XLA:CPU executable holds
    memory mappings of its own (measured: 200 small jitted functions add 670 to
    /proc/self/maps, and jax.clear_caches() gives them back), and Linux caps a process at
    vm.max_map_count (65530 here). The whole suite in one process compiles thousands of
    programs, eager operations included, and the fresh-clone CI runs of 2026-12-17 and
    2026-12-18 died in XLA's compiler (SIGSEGV) late in the run, in whichever file came
    late, while every file alone passes. JAXDMPC_TEST_MAPS=FILE appends the count per file
    (before and after the clear) to FILE."""
    yield
    log = os.environ.get("JAXDMPC_TEST_MAPS")
    before = _map_count() if log else 0
    jax.clear_caches()
    if log:
        with open(log, "a") as f:
            f.write(f"{request.module.__name__} {before} {_map_count()}\n")


def pytest_collection_modifyitems(config, items):
    """tests/test_sweep.py first. In the whole suite's process, XLA's CPU compiler (jaxlib
    0.10.2) crashed compiling the tiny sweep's program after the other files had run (3 of 3
    fresh-clone CI runs on 2026-12-17: SIGABRT and SIGSEGV in the persistent cache's
    serialisation, then SIGSEGV in the compile itself with that cache off); the file alone, in
    a fresh process, passes. Root cause not isolated."""
    items.sort(key=lambda item: 0 if item.path.name == "test_sweep.py" else 1)
