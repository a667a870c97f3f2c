"""The matmul convolutions compute exactly flax's strided Conv and ConvTranspose, values and gradients."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfa_jax.nets import layers


def _flax_down(x, w, b):
  return nn.Conv(w.shape[-1], (4, 4), strides=(2, 2), padding=((1, 1), (1, 1))).apply(
      {"params": {"kernel": w, "bias": b}}, x)


def _flax_up(x, w, b):
  return nn.ConvTranspose(w.shape[-1], (4, 4), strides=(2, 2), padding=((2, 2), (2, 2))).apply(
      {"params": {"kernel": w, "bias": b}}, x)


CASES = [(2, 12, 1, 5), (3, 8, 3, 4), (1, 6, 16, 8), (2, 96, 1, 4)]


@pytest.mark.parametrize("b,h,cin,cout", CASES)
@pytest.mark.parametrize("impl", layers.IMPLS)
def test_conv_down_matches_flax_conv(b, h, cin, cout, impl):
  k1, k2, k3 = jax.random.split(jax.random.PRNGKey(h * cin + cout), 3)
  x = jax.random.normal(k1, (b, h, h, cin))
  w = jax.random.normal(k2, (4, 4, cin, cout))
  bias = jax.random.normal(k3, (cout,))
  ours = layers.ConvDown(cout, impl).apply({"params": {"kernel": w, "bias": bias}}, x)
  ref = _flax_down(x, w, bias)
  assert ours.shape == ref.shape == (b, h // 2, h // 2, cout)
  np.testing.assert_allclose(ours, ref, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("b,h,cin,cout", CASES)
@pytest.mark.parametrize("impl", layers.IMPLS)
def test_conv_up_matches_flax_conv_transpose(b, h, cin, cout, impl):
  k1, k2, k3 = jax.random.split(jax.random.PRNGKey(7 * h + cin), 3)
  x = jax.random.normal(k1, (b, h, h, cin))
  w = jax.random.normal(k2, (4, 4, cin, cout))
  bias = jax.random.normal(k3, (cout,))
  ours = layers.ConvUp(cout, impl).apply({"params": {"kernel": w, "bias": bias}}, x)
  ref = _flax_up(x, w, bias)
  assert ours.shape == ref.shape == (b, 2 * h, 2 * h, cout)
  np.testing.assert_allclose(ours, ref, rtol=1e-4, atol=1e-4)


def test_gradients_match_flax():
  """Input and kernel gradients of both layers agree with flax's (the slow path this replaces)."""
  k1, k2, k3 = jax.random.split(jax.random.PRNGKey(3), 3)
  x = jax.random.normal(k1, (2, 8, 8, 3))
  w = jax.random.normal(k2, (4, 4, 3, 4))
  g = jax.random.normal(k3, (2, 4, 4, 4))
  gu = jax.random.normal(k3, (2, 16, 16, 4))
  zero = jnp.zeros(4)
  for fast, ref, cot in [(lambda x, w: layers.conv_down(x, w), lambda x, w: _flax_down(x, w, zero), g),
                         (lambda x, w: layers.conv_up(x, w), lambda x, w: _flax_up(x, w, zero), gu)]:
    gf = jax.grad(lambda x, w: jnp.sum(fast(x, w) * cot), argnums=(0, 1))(x, w)
    gr = jax.grad(lambda x, w: jnp.sum(ref(x, w) * cot), argnums=(0, 1))(x, w)
    for a, b in zip(gf, gr):
      np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_bfloat16_compute_is_close_and_returns_float32():
  k1, k2 = jax.random.split(jax.random.PRNGKey(5))
  x = jax.random.uniform(k1, (2, 12, 12, 8))
  w = jax.random.normal(k2, (4, 4, 8, 4)) * 0.1
  for fast, ref in [(layers.conv_down, lambda x, w: _flax_down(x, w, jnp.zeros(4))),
                    (layers.conv_up, lambda x, w: _flax_up(x, w, jnp.zeros(4)))]:
    y = fast(x, w, "matmul", jnp.bfloat16)
    assert y.dtype == jnp.float32
    np.testing.assert_allclose(y, ref(x, w), rtol=3e-2, atol=3e-2)


def test_same_parameters_as_flax_layers():
  x = jnp.zeros((1, 8, 8, 3))
  ours_down = layers.ConvDown(5).init(jax.random.PRNGKey(0), x)["params"]
  ref_down = nn.Conv(5, (4, 4), strides=(2, 2), padding=((1, 1), (1, 1))).init(jax.random.PRNGKey(0), x)["params"]
  ours_up = layers.ConvUp(5).init(jax.random.PRNGKey(0), x)["params"]
  ref_up = nn.ConvTranspose(5, (4, 4), strides=(2, 2), padding=((2, 2), (2, 2))).init(jax.random.PRNGKey(0), x)["params"]
  for ours, ref in [(ours_down, ref_down), (ours_up, ref_up)]:
    assert jax.tree_util.tree_map(jnp.shape, ours) == jax.tree_util.tree_map(jnp.shape, ref)


def test_unknown_impl_is_rejected():
  with pytest.raises(ValueError, match="conv impl"):
    layers.conv_down(jnp.zeros((1, 4, 4, 1)), jnp.zeros((4, 4, 1, 1)), impl="winograd")
