"""hqp_jax.padded: unpadded refs read into power-of-two blocks inside a Pallas kernel
(interpret mode here; the GPU lowering is checked with the kernels that use it, in
test_nullspace and test_triangular)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.experimental import pallas as pl

from hqp_jax import padded


def _in_kernel(fn, x, shape):
    def kernel(x_ref, o_ref):
        o_ref[...] = fn(x_ref)

    return pl.pallas_call(kernel, out_shape=jax.ShapeDtypeStruct(shape, x.dtype),
                          interpret=True)(x)


@pytest.mark.timeout(120)
def test_block_pads_with_zeros_or_the_identity():
    """A (15, 7) array in a (16, 16) block: its values top-left, zeros elsewhere, or with
    ``eye`` ones on the padded diagonal (exact)."""
    x = jnp.asarray(np.random.default_rng(0).normal(size=(15, 7)))
    want = np.zeros((16, 16))
    want[:15, :7] = np.asarray(x)
    got = _in_kernel(lambda r: padded.block(r, (16, 16)), x, (16, 16))
    np.testing.assert_array_equal(np.asarray(got), want)
    eye = want.copy()
    eye[np.arange(7, 16), np.arange(7, 16)] = 1.0
    got = _in_kernel(lambda r: padded.block(r, (16, 16), eye=True), x, (16, 16))
    np.testing.assert_array_equal(np.asarray(got), eye)
    vec = jnp.arange(5.0)
    got = _in_kernel(lambda r: padded.block(r, (16,)), vec, (16,))
    np.testing.assert_array_equal(np.asarray(got), np.r_[np.arange(5.0), np.zeros(11)])


@pytest.mark.timeout(120)
def test_load_clamps_indices_and_masks_lanes():
    """``load`` reads ``ref[idx]`` on the masked lanes (a transposed read here) and 0 on the
    others, whatever their (out-of-range) index."""
    x = jnp.asarray(np.random.default_rng(1).normal(size=(3, 5)))

    def transposed(ref):
        r = jax.lax.broadcasted_iota(jnp.int32, (8, 8), 0)
        c = jax.lax.broadcasted_iota(jnp.int32, (8, 8), 1)
        return padded.load(ref, (c - 2, r), (c >= 2) & (c < 5) & (r < 5))

    got = _in_kernel(transposed, x, (8, 8))
    want = np.zeros((8, 8))
    want[:5, 2:5] = np.asarray(x).T
    np.testing.assert_array_equal(np.asarray(got), want)
