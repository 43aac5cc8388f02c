"""Strict JAX settings for every test.

* 2 host CPU devices, so that sharding tests see more than one device;
* rank promotion raises: an accidental broadcast between a (n,) and a (n, 1) is an error;
* a persistent compilation cache under .jax_cache/ cuts repeated compile time between runs.
x64 stays off by default: the library's hot path is float32. Tests that compare against a
float64 reference (centralized Newton, IPOPT, finite differences) enable it locally with
``jax.enable_x64(True)`` and say why.
"""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
_cache = os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache")
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
