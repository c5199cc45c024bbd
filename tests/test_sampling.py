"""Sampling tables restricted to the pixels they read, and 3x3 convolutions at listed pixels."""
import fakes
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sbevnet_jax import sampling


def _random_table(rng, p, n_src, zero_frac=0.3):
  idx = rng.integers(0, n_src, (p, 4)).astype(np.int32)
  w = rng.uniform(0, 1, (p, 4)).astype(np.float32)
  w[rng.uniform(size=(p, 4)) < zero_frac] = 0
  return idx, w


def test_compact_table_reads_the_same_values():
  rng = np.random.default_rng(0)
  rows, cols, k = 7, 9, 5
  idx, w = _random_table(rng, 30, rows * cols)
  src = rng.standard_normal((2, rows, cols, k)).astype(np.float32)
  pixels, idx2 = sampling.compact_table(idx, w, rows * cols)
  assert np.all(np.diff(pixels) > 0)
  assert set(pixels) == set(idx[w != 0])                        # exactly the pixels read
  compact = src.reshape(2, -1, k)[:, pixels]
  np.testing.assert_allclose(sampling.apply_table(compact, idx2, w),
                             sampling.apply_table(src, idx, w), rtol=1e-6)


def test_compact_table_rejects_out_of_range_indices():
  with pytest.raises(ValueError, match="outside a source of 10 pixels"):
    sampling.compact_table(np.full((2, 4), 10, np.int32), np.ones((2, 4), np.float32), 10)


def test_dilate3x3_closed_form():
  rows, cols = 5, 6
  got = sampling.dilate3x3(np.array([0, 2 * cols + 3]), rows, cols)   # a corner, an inner pixel
  want = {0, 1, cols, cols + 1}
  want |= {r * cols + c for r in (1, 2, 3) for c in (2, 3, 4)}
  assert list(got) == sorted(want)


@pytest.mark.parametrize("rows,cols", [(6, 5), (3, 8)])
def test_conv3x3_at_listed_pixels_equals_the_dense_convolution(rows, cols):
  rng = np.random.default_rng(2)
  x = rng.standard_normal((2, rows, cols, 3)).astype(np.float32)
  kernel = rng.standard_normal((3, 3, 3, 4)).astype(np.float32)
  dense = jax.lax.conv_general_dilated(x, kernel, (1, 1), ((1, 1), (1, 1)),
                                       dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                       precision="highest").reshape(2, -1, 4)
  out_pixels = np.array([0, cols - 1, cols + 1, rows * cols - 1], np.int32)   # corners + inner
  # inputs given as the dilated set only, in its compact order
  in_pixels = sampling.dilate3x3(out_pixels, rows, cols)
  nbr = sampling.conv3x3_neighbours(out_pixels, in_pixels, rows, cols)
  assert nbr.shape == (4, 9) and nbr[0, 0] == in_pixels.size   # corner: zero row
  with jax.default_matmul_precision("highest"):
    got = sampling.conv3x3_at(jnp.asarray(x.reshape(2, -1, 3)[:, in_pixels]), kernel, nbr)
  np.testing.assert_allclose(got, dense[:, out_pixels], atol=1e-5)


def test_conv3x3_neighbours_refuses_missing_inputs():
  with pytest.raises(ValueError, match="not in in_pixels"):
    sampling.conv3x3_neighbours(np.array([7]), np.array([7]), 4, 4)


@pytest.mark.parametrize("n_in,n_out", [(16, 64), (4, 16), (128, 512)])
def test_align_corners_upsample_puts_input_positions_where_geometry_says(n_in, n_out):
  """The stereo-BEV x4 upsample (align_corners=True) holds input position o (n_in-1)/(n_out-1)
  at output index o; `geometry.align_corners_index` inverts it (what the exact stereo table
  assumes about the map it reads)."""
  from sbevnet_jax import geometry
  ramp = np.arange(n_in, dtype=np.float32)[None, :, None, None] * np.ones((1, 1, 3, 1), np.float32)
  up = np.asarray(sampling.resize_bilinear(jnp.asarray(ramp), n_out, 3, align_corners=True))
  held = up[0, :, 0, 0]                                         # input position at each output
  np.testing.assert_allclose(held, np.arange(n_out) * (n_in - 1) / (n_out - 1), atol=1e-4)
  np.testing.assert_allclose(geometry.align_corners_index(held, n_in, n_out), np.arange(n_out),
                             atol=1e-3)


@pytest.mark.parametrize("align_corners", [True, False])
@pytest.mark.parametrize("size,out", [((4, 3), (16, 12)), ((5, 7), (9, 3)), ((1, 2), (6, 8))])
def test_resize_matmul_form_equals_the_lerp_form(align_corners, size, out):
  """The one-hot-product form (the stereo BEV's upsample) gives the lerp's values exactly."""
  x = fakes.normal(3, (2,) + size + (5,))
  lerp = sampling.resize_bilinear(x, *out, align_corners=align_corners)
  mat = sampling.resize_bilinear(x, *out, align_corners=align_corners, form="matmul")
  assert mat.shape == (2,) + out + (5,)
  np.testing.assert_array_equal(mat, lerp)
  with pytest.raises(ValueError, match="form='gather'"):
    sampling.resize_bilinear(x, *out, align_corners=align_corners, form="gather")


def test_constant_table_gradient_equals_the_gathers_gradient():
  """A numpy (constant) shared table takes the hand-written scatter-add gradient; it must give
  the values and the source gradient autodiff gives for the same table as jax arrays,
  including taps that several cells share and zero-weight taps."""
  rng = np.random.default_rng(0)
  src = jnp.asarray(rng.normal(size=(2, 5, 6, 3)), jnp.float32)
  idx = rng.integers(0, 30, size=(40, 4)).astype(np.int32)
  idx[:8] = idx[8:16]                                            # repeated reads
  w = rng.uniform(size=(40, 4)).astype(np.float32)
  w[::5, 2] = 0.0
  r = jnp.asarray(rng.normal(size=(2, 40, 3)), jnp.float32)

  def loss(s, i, ww):
    return jnp.sum(sampling.apply_table(s, i, ww) * r)
  v_np, g_np = jax.jit(jax.value_and_grad(lambda s: loss(s, idx, w)))(src)
  v_jx, g_jx = jax.jit(jax.value_and_grad(lambda s: loss(s, jnp.asarray(idx), jnp.asarray(w))))(src)
  np.testing.assert_allclose(v_np, v_jx, rtol=1e-6)
  np.testing.assert_allclose(g_np, g_jx, rtol=1e-6, atol=1e-6)
  assert float(jnp.max(jnp.abs(g_np))) > 0
  np.testing.assert_array_equal(sampling.apply_table(src, idx, w),
                                sampling.apply_table(src, jnp.asarray(idx), jnp.asarray(w)))
  # the numpy table really takes the hand-written gradient (equal values alone would not show it)
  assert "custom_vjp" in str(jax.make_jaxpr(lambda s: sampling.apply_table(s, idx, w))(src))
  assert "custom_vjp" not in str(jax.make_jaxpr(
      lambda s: sampling.apply_table(s, jnp.asarray(idx), jnp.asarray(w)))(src))


def test_after_gradient_is_exact_and_depends_on_the_gradient():
  x = jnp.asarray(np.random.default_rng(1).normal(size=(2, 3, 4)), jnp.float32)
  g = jnp.asarray(np.random.default_rng(2).normal(size=(2, 5, 6, 7)), jnp.float32)
  np.testing.assert_array_equal(sampling.after_gradient(x, g), x)
  jaxpr = jax.make_jaxpr(sampling.after_gradient)(x, g)
  g_var = jaxpr.jaxpr.invars[1]
  assert any(v is g_var for e in jaxpr.jaxpr.eqns for v in e.invars)   # g is read
