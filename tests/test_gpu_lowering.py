"""The GPU rollout's Triton kernels, checked on this CPU-only machine: the batched rollout
(``sim.rollout_fn``, 8 envs, 3 steps) is lowered for CUDA with the backend reported as a GPU
(so that every ``impl="auto"`` picks its Pallas kernel) and float32 (x64 off, as on a GPU), and
MLIR's verifier must accept each Triton module (tests/triton_verify.py). Cross-platform lowering
alone accepted an ill-typed select that the H100 then refused (2026-12-15)."""
import jax
import pytest
from triton_verify import verified

from hqp_jax import controller, dynamics, qp, sim
from hqp_jax import robot as robot_mod

# config → (controller keywords, the file of the kernel each solved level must lower, how many
# times per level, how many levels are solved, how many null-space kernels): the warm
# active-set step and the compacted fallback's corrections (CascadeConfig.repair_iters: one
# loop body, lowered once and unrolled on a GPU) for the fast-path configs, one ADMM kernel for
# ADMM; the null spaces between levels are nullspace.py's Gram–Schmidt kernel in every config:
# level 2's on the gathered frozen rows and on the full stack (cascade._frozen_null_basis).
# The fast-path configs solve levels 1 and 2 only: the paper's level 2 (a joint task on every
# dof) has full rank by structure, so the regularization is not computed (cascade.solve's
# full_rank). ADMM levels solve it too, on its null space likewise (two more kernels). A
# posture level 2 on three joints pins the space too (12 + 3 rows) but not by structure: the
# regularization is solved, after a first stage of level 2's task rows where it can be
# skipped when pinned (cascade._level), three more kernels. Every config also lowers one
# triangular.py kernel: the step's L⁻ᵀ of the Cholesky factor of M (cascade.solve).
YAWS = ("lift", "left_shoulder_yaw", "right_shoulder_yaw")
CONFIGS = {
    "default": ({}, "kkt.py", 2, 2, 2),  # kkt="sweep" on a GPU
    "posture": ({"nullspace_joints": YAWS}, "kkt.py", 2, 3, 5),  # the regularization solved
    "fused": ({"kkt": "fused"}, "active_set_kernel.py", 2, 2, 2),  # the step, one kernel
    "admm": ({"qp": qp.ADMMSettings(grad="implicit")}, "qp_kernel.py", 1, 3, 4),  # ADMM levels
}


@pytest.mark.timeout(300)
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_gpu_rollout_triton_modules_verify(name, monkeypatch):
    kw, level_kernel, per_level, levels, null_spaces = CONFIGS[name]
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    with jax.enable_x64(False):
        robot = robot_mod.load()
        mx = dynamics.put_model(robot)
        ctrl = controller.paper_controller(robot, "rhqp", batch_axis=sim.BATCH_AXIS,
                                           **kw)
        ref = sim.home_tracking(ctrl, mx)
        devices = tuple(jax.devices())[:1]
        fn = sim.rollout_fn(ctrl, 3, (), None, devices)
        args = sim.shard_args(devices, mx, sim.random_inputs(robot, 8, seed=0), ref)
        with verified() as errors:
            text = fn.trace(*args).lower(lowering_platforms=("cuda",)).as_text()
    assert errors == []
    files = sorted(k.rsplit("/", 1)[-1].split(":")[0] for k in errors.kernels)
    assert files == sorted([level_kernel] * levels * per_level
                           + ["nullspace.py"] * null_spaces + ["triangular.py"]), errors.kernels
    assert (text.count("__gpu$xla.gpu.triton") == errors.lowered
            == levels * per_level + null_spaces + 1)
    # no kernel loops as scf.while: qp_kernel's early stop written with while_loops aborted
    # Triton's compiler on an H200 (2026-12-20) though the verifier accepted it
    assert not any("scf.while" in str(m) for m in errors.modules)
