"""experiments/kernel_profile.py: the trace reader behind the GPU kernel profiles of issue 5.

Its numbers come from the GPU; here (CPU) the parts it is built from are checked against what
they must give by construction: interval unions, the bytes of HLO types, the buffer bytes of
a compiled product, and one traced program whose thunks are found and summed."""

from __future__ import annotations

import importlib.util
import pathlib
import re

import jax
import jax.numpy as jnp
import pytest

_PATH = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "kernel_profile.py"
_spec = importlib.util.spec_from_file_location("kernel_profile", _PATH)
kp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(kp)


def _scan_program(x):
    """A product in a loop: a while body of its own, a fused computation, a reducer."""

    def body(c, _):
        return jnp.tanh(c @ x) + 1.0, None

    return jax.lax.scan(body, x, None, length=4)[0].sum()


def test_union_length_merges_overlaps_and_keeps_gaps():
    assert kp.union_length([]) == 0.0
    assert kp.union_length([(0.0, 2.0), (1.0, 3.0), (5.0, 6.0)]) == 4.0
    assert kp.union_length([(5.0, 6.0), (0.0, 10.0)]) == 10.0  # one contains the other


def test_shape_bytes_reads_array_and_tuple_types():
    assert kp.shape_bytes("f32[8192,74]{1,0}") == 8192 * 74 * 4
    assert kp.shape_bytes("(s32[], f64[3,2]{1,0}, pred[5])") == 4 + 48 + 5
    assert kp.shape_bytes("token[]") == 0


def test_buffer_bytes_of_a_compiled_product_are_its_operands_and_result():
    a = jnp.ones((64, 32), jnp.float32)
    b = jnp.ones((32, 16), jnp.float32)
    text = jax.jit(lambda a, b: a @ b).lower(a, b).compile().as_text()
    table = kp.hlo_buffer_bytes(text)
    # whatever XLA names the product, one instruction reads both operands and writes the result
    want = (64 * 32 + 32 * 16 + 64 * 16) * 4
    assert any(r["bytes"] == want for r in table.values()), table


def test_trace_of_a_program_is_read_and_summed(tmp_path):
    kernels, source, table = kp.profile(
        _scan_program, (jnp.ones((128, 128), jnp.float32),), str(tmp_path)
    )
    assert kernels, source
    s = kp.summarise(kernels, table, bandwidth=1e10, top=5)
    assert 0.0 < s["busy_us"] <= s["span_us"] + 1e-6
    assert s["idle_us"] == pytest.approx(s["span_us"] - s["busy_us"])
    bands = s["kernel_time_share_by_bandwidth_band"]
    assert sum(bands.values()) == pytest.approx(1.0)
    assert sum(r["share_of_kernel_time"] for r in s["rows"]) <= 1.0 + 1e-9
    # control-flow thunks (the scan's while) are counted through their bodies only
    assert all(r["opcode"] not in kp.CONTAINERS for r in s["rows"])


def test_summarise_refuses_an_empty_trace():
    with pytest.raises(ValueError, match="kernels: empty"):
        kp.summarise([], {}, bandwidth=1e10)


def test_aot_kernel_listing_counts_loop_bodies_and_skips_fused_computations():
    """experiments/aot_kernels.py's listing (its numbers come from an H100 compile; the
    reading is checked on this CPU's): a scan's body is a computation of its own, fused
    computations and reducers launch nothing, control flow is no kernel."""
    spec = importlib.util.spec_from_file_location("aot_kernels", _PATH.parent / "aot_kernels.py")
    ak = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ak)

    text = jax.jit(_scan_program).lower(jnp.ones((64, 64), jnp.float32)).compile().as_text()
    listed = ak.launching_kernels(text, batch=1)
    assert any(name.startswith("ENTRY ") for name in listed), listed
    assert len(listed) >= 2, listed  # the entry and the loop's body at least
    fused = set(ak._NOT_LAUNCHING.findall(text))
    assert fused and not fused & {n.removeprefix("ENTRY ") for n in listed}
    for r in listed.values():
        assert r["kernels"] == sum(r["by_opcode"].values()) > 0
        assert not set(r["by_opcode"]) & ak.NO_KERNEL
    # every kernel in order: the same kernels and bytes as the summary, each with its result
    # type and the instructions it reads (names defined in the module)
    every = ak.launching_kernels(text, batch=1, every=True)
    defined = set(re.findall(r"%([\w.\-]+)\s*=", text))
    for name, r in every.items():
        order = r["kernels_in_order"]
        assert len(order) == r["kernels"] == listed[name]["kernels"]
        assert sum(k["bytes_per_instance"] for k in order) == pytest.approx(r["bytes_per_instance"])
        assert all(k["result"] and set(k["operands"]) <= defined for k in order), order
