"""scripts/bench_gpu.py's kernel breakdown (``--trace``): the device time of a profiled run,
attributed to the ``hqp.*`` named scopes through the optimized HLO's metadata.

On a small jitted function with two scopes, on the CPU (the GPU's trace has the same stats on
its stream lines; the script's figures come from there): every scope's work is found, its
time is positive and the heavier scope is the slower one.
"""

import pathlib
import sys

import jax
import jax.numpy as jnp
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "scripts"))
import bench_gpu  # noqa: E402


def _f(x):
    with jax.named_scope("hqp.light"):
        y = jnp.tanh(x) + 1.0
    with jax.named_scope("hqp.heavy"):
        for _ in range(3):  # a few chained solves: clearly more work than one tanh
            y = jnp.linalg.solve(y @ jnp.swapaxes(y, -1, -2) + 100.0 * jnp.eye(96), y)
    return y


def test_scope_key_reads_the_hqp_scopes_only():
    name = "jit(run)/while/body/hqp.controller/vmap(x)/hqp.cascade/hqp.level1/hqp.qp/dot"
    assert bench_gpu.scope_key(name, 2) == "hqp.controller/hqp.cascade"
    assert bench_gpu.scope_key(name, 9) == "hqp.controller/hqp.cascade/hqp.level1/hqp.qp"
    assert bench_gpu.scope_key("hqp.physics/jvp(hqp.physics)/add", 3) == "hqp.physics"
    assert bench_gpu.scope_key("jit(f)/add", 3) == "(outside hqp scopes)"
    assert bench_gpu.scope_key(None, 3) == "(outside hqp scopes)"


_HLO = """\
%wrapped_copy_computation (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %c = f32[4]{0} copy(%p), metadata={op_name="jit(f)/hqp.cascade/hqp.qp/copy"}
}

%on_true (a: f32[4]) -> f32[4] {
  %a = f32[4]{0} parameter(0)
  ROOT %neg = f32[4]{0} negate(%a)
}

%body (t: f32[4]) -> f32[4] {
  %t = f32[4]{0} parameter(0)
  %pred = pred[] constant(true)
  ROOT %cond.1 = f32[4]{0} conditional(%pred, %t, %t), true_computation=%on_true, \
false_computation=%on_true
}

ENTRY %main (x: f32[4]) -> f32[4] {
  %x = f32[4]{0} parameter(0)
  %wrapped_copy = f32[4]{0} fusion(%x), kind=kLoop, calls=%wrapped_copy_computation
  ROOT %while.3 = f32[4]{0} while(%wrapped_copy), condition=%body, body=%body, \
metadata={op_name="jit(f)/hqp.physics/while"}
}
"""


def test_hlo_scopes_follow_fusions_and_callers():
    sc = bench_gpu.hlo_scopes(_HLO)
    assert "hqp.qp" in sc["wrapped_copy"]  # its called computation's root, whatever its name
    assert "hqp.physics" in sc["cond.1"]  # the while's, for an op of its body
    assert "hqp.physics" in sc["neg"]  # two levels down, through true_computation=


@pytest.mark.timeout(120)
def test_kernel_breakdown_attributes_time_to_scopes(tmp_path):
    x = jnp.ones((4, 96, 96)) * 0.01
    compiled = jax.jit(jax.vmap(_f)).lower(x).compile()
    hlo = compiled.as_text()
    scopes = bench_gpu.hlo_scopes(hlo)
    assert any("hqp.heavy" in v for v in scopes.values())
    assert any("hqp.light" in v for v in scopes.values())
    jax.block_until_ready(compiled(x))
    batch = 4  # x's leading axis; one step
    br = bench_gpu.kernel_breakdown(lambda: compiled(x), hlo, str(tmp_path), batch=batch,
                                    steps=1, top_ops=2)
    by = br["by_scope"]
    assert by["hqp.heavy"]["ns"] > by["hqp.light"]["ns"] > 0
    assert by["hqp.heavy"]["launches_per_step"] >= 1
    assert br["busy_ns"] >= by["hqp.heavy"]["ns"] and br["wall_s"] > 0
    # Per HLO op, most device time first, each with its scope. Which op comes first is a
    # timing (the heavy scope's time is split over several ops, each of which may take less
    # than the one tanh), so only the order and the attribution are asserted.
    top = br["top_ops"]
    assert len(top) == 2 and {o["scope"] for o in top} <= set(by)
    assert [o["ns_per_env_step"] for o in top] == sorted(
        (o["ns_per_env_step"] for o in top), reverse=True)
    # The ops past top_ops add up with the listed ones to the scopes' total, time and launches.
    rest = br["rest_ops"]
    assert rest["n_ops"] >= 1
    assert all(o["ns_per_env_step"] * batch >= rest["ns_per_launch"] for o in top)  # ≥ its mean
    assert sum(o["ns_per_env_step"] for o in top) + rest["ns_per_env_step"] == pytest.approx(
        sum(r["ns_per_env_step"] for r in by.values()), rel=1e-9)
    assert sum(o["launches_per_step"] for o in top) + rest["launches_per_step"] == pytest.approx(
        sum(r["launches_per_step"] for r in by.values()), rel=1e-12)
    assert rest["ns_per_launch"] == pytest.approx(
        rest["ns_per_env_step"] * batch / rest["launches_per_step"], rel=1e-12)


def test_predict_largest_doubles_along_the_measured_memory_line():
    # 1 MiB fixed + 1 KiB per env, measured at 1024 and 4096 envs
    fit = [(1024, 2**20 + 1024 * 2**10), (4096, 2**20 + 4096 * 2**10)]
    # budget 100 MiB: 1 MiB + b KiB <= 100 MiB  ->  b <= 101 376; powers of two times 4096
    assert bench_gpu.predict_largest(fit, 100 * 2**20) == 65536
    assert bench_gpu.predict_largest(fit, (1 + 65536 / 1024) * 2**20) == 65536  # on the line
    assert bench_gpu.predict_largest(fit, (1 + 65536 / 1024) * 2**20 - 1) == 32768
    # one point: through the origin; a budget below the measured batch keeps it (it ran)
    assert bench_gpu.predict_largest([(100, 1000)], 4000) == 400
    assert bench_gpu.predict_largest([(100, 1000)], 10) == 100
    # memory flat or falling between the two points: through the origin, not a runaway
    assert bench_gpu.predict_largest([(65536, 10**9), (262144, 10**9)], 4.5e9) == 1048576
    assert bench_gpu.predict_largest([(65536, 2 * 10**9), (262144, 10**9)], 4.5e9) == 1048576
    # a zero-byte point and a huge budget: capped at max_factor times the largest batch
    assert bench_gpu.predict_largest([(4, 0)], 1e30) == 4 * 256
    assert bench_gpu.predict_largest([(4, 10)], 1e30, max_factor=8) == 32


def test_need_bytes_and_memory_limit():
    mem = dict(argument_size_in_bytes=1, output_size_in_bytes=2, temp_size_in_bytes=4,
               generated_code_size_in_bytes=8)
    assert bench_gpu.need_bytes(mem) == 7
    assert bench_gpu.need_bytes(None) is None
    assert bench_gpu.need_bytes(dict(argument_size_in_bytes=1)) is None
    assert bench_gpu.device_memory_limit(jax.devices("cpu")[0], 1.5) == 3 * 2**19
    assert bench_gpu.device_memory_limit(jax.devices("cpu")[0], None) is None  # CPU: no stats


def test_self_times_union_and_nesting():
    # CPU: a loop thunk [0, 10) with its body [2, 5) inside; then [12, 14)
    evs = [[0, 10, "loop", 10], [2, 5, "body", 3], [12, 14, "after", 2]]
    assert bench_gpu.self_times(evs, nested_only_in_command_buffers=False) == 12
    assert {e[2]: e[3] for e in evs} == {"loop": 7, "body": 3, "after": 2}
    # GPU: two kernels that overlap by jitter keep their durations (busy is the union); a
    # command buffer loses the kernels inside it
    evs = [[0, 10, "fusion.1", 10], [9, 12, "fusion.2", 3], [2, 4, "fusion.3", 2],
           [20, 30, "command_buffer_7", 10], [21, 25, "fusion.4", 4]]
    assert bench_gpu.self_times(evs, nested_only_in_command_buffers=True) == 22
    t = {e[2]: e[3] for e in evs}
    assert t["fusion.1"] == 10 and t["fusion.2"] == 3 and t["fusion.3"] == 2
    assert t["command_buffer_7"] == 6 and t["fusion.4"] == 4


def test_self_times_innermost_command_buffer_and_union():
    # two kernels inside a command buffer, the second overlapping the first by jitter: both
    # come out of the command buffer (not the second out of the first)
    evs = [[20, 30, "command_buffer_7", 10], [21, 25, "fusion.1", 4], [24, 27, "fusion.2", 3]]
    assert bench_gpu.self_times(evs, nested_only_in_command_buffers=True) == 10
    t = {e[2]: e[3] for e in evs}
    assert t == {"command_buffer_7": 3, "fusion.1": 4, "fusion.2": 3}
    assert bench_gpu.interval_union([(0, 10), (5, 12), (20, 21)]) == 13


def test_idle_gaps_keys_each_gap_by_its_two_ends():
    # [0, 10) a; [12, 15) b (gap 2: a -> b); [14, 30) cb with c inside; [40, 41) d (gap 10:
    # cb -> d); an event inside the span never opens a gap
    evs = [(0, 10, "a"), (12, 15, "b"), (14, 30, "command_buffer_1"), (16, 20, "c"),
           (40, 41, "d"), (1, 5, "inner")]
    g = bench_gpu.idle_gaps(evs)
    assert g["idle_ns"] == 12 and g["n_gaps"] == 2
    assert g["top"] == [("command_buffer_1 -> d", 10, 1), ("a -> b", 2, 1)]
    assert g["hist"]["<1"]["n"] == 2  # both under 1 µs
    assert bench_gpu.idle_gaps([])["idle_ns"] == 0


def test_command_buffer_cover_counts_the_kernels_inside_graphs():
    evs = [(0, 10, "command_buffer_1"), (1, 8, "fusion.1"), (2, 9, "fusion.2"),
           (20, 25, "fusion.3")]
    assert bench_gpu.command_buffer_cover(evs) == (10.0, 14.0)  # 14 > 10: concurrent inside
    assert bench_gpu.command_buffer_cover([(0, 5, "fusion.1")]) == (0.0, 0.0)
    assert bench_gpu.short_scope("hqp.controller/hqp.cascade/hqp.level1/hqp.qp") == "level1/qp"
