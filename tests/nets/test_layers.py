"""lfa_jax.nets.layers: every impl equals flax's Conv / ConvTranspose (values, gradients, params), f32 and bf16."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfa_jax.nets import layers

FAST = [impl for impl in layers.IMPLS if impl != "flax"]
# (batch, side, Cin, Cout): C = 1 and 3 on either side, odd channel counts, the network's 6x6 and 48x48 sides.
DOWN_CASES = [(2, 8, 1, 4), (2, 12, 3, 5), (1, 6, 16, 8), (1, 48, 1, 8)]
UP_CASES = [(2, 4, 5, 1), (2, 6, 4, 3), (1, 6, 16, 8), (1, 3, 3, 2)]
TOL = {"float32": 1e-4, "bfloat16": 3e-2}  # max |ours - flax f32| / max |flax f32|


def _flax_layer(kind, cout):
  if kind == "down":
    return nn.Conv(cout, (4, 4), strides=(2, 2), padding=((1, 1), (1, 1)))
  return nn.ConvTranspose(cout, (4, 4), strides=(2, 2), padding=((2, 2), (2, 2)))


def _our_layer(kind, cout, impl, dtype):
  return (layers.ConvDown if kind == "down" else layers.ConvUp)(cout, impl, jnp.dtype(dtype))


def _problem(kind, b, h, cin, cout):
  kx, kw, kb, kg = jax.random.split(jax.random.PRNGKey(1000 * h + 10 * cin + cout), 4)
  x = jax.random.normal(kx, (b, h, h, cin))
  params = {"kernel": jax.random.normal(kw, (4, 4, cin, cout)) / np.sqrt(16 * cin),
            "bias": jax.random.normal(kb, (cout,))}
  side = h // 2 if kind == "down" else 2 * h
  g = jax.random.normal(kg, (b, side, side, cout))  # cotangent for the VJP
  return x, params, g


def _value_and_grads(module, x, params, g):
  def f(x, p):
    return module.apply({"params": p}, x)

  y, vjp = jax.vjp(f, x, params)
  dx, dp = vjp(g)
  return y, dx, dp["kernel"], dp["bias"]


def _rel_err(a, b):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12))


@functools.lru_cache(maxsize=None)
def _reference(kind, case):
  b, h, cin, cout = case
  x, params, g = _problem(kind, b, h, cin, cout)
  return jax.jit(lambda x, p, g: _value_and_grads(_flax_layer(kind, cout), x, p, g))(x, params, g)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
@pytest.mark.parametrize("impl", FAST)
@pytest.mark.parametrize("kind,case", [("down", c) for c in DOWN_CASES] + [("up", c) for c in UP_CASES])
def test_values_and_gradients_match_flax(kind, case, impl, dtype):
  b, h, cin, cout = case
  x, params, g = _problem(kind, b, h, cin, cout)
  ref = _reference(kind, case)
  ours = jax.jit(lambda x, p, g: _value_and_grads(_our_layer(kind, cout, impl, dtype), x, p, g))(x, params, g)
  for name, o, r in zip(("y", "dx", "dkernel", "dbias"), ours, ref):
    assert o.shape == r.shape, name
    assert o.dtype == jnp.float32, name
    err = _rel_err(o, r)
    assert err < TOL[dtype], f"{kind} {impl} {dtype} {case}: {name} relative error {err:.2e}"


@pytest.mark.parametrize("impl", layers.IMPLS)
@pytest.mark.parametrize("kind", ["down", "up"])
def test_params_match_flax(kind, impl):
  x = jnp.zeros((1, 8, 8, 3))
  ours = _our_layer(kind, 6, impl, "float32").init(jax.random.PRNGKey(0), x)["params"]
  ref = _flax_layer(kind, 6).init(jax.random.PRNGKey(0), x)["params"]
  assert jax.tree_util.tree_map(jnp.shape, ours) == jax.tree_util.tree_map(jnp.shape, ref)
  count = lambda t: sum(int(np.size(v)) for v in jax.tree_util.tree_leaves(t))
  assert count(ours) == count(ref) == 4 * 4 * 3 * 6 + 6


@pytest.mark.parametrize("impl", FAST)
def test_functions_match_flax_path_and_jit(impl):
  x, params, _ = _problem("down", 2, 8, 3, 4)
  k = params["kernel"]
  down = jax.jit(lambda x, k: layers.conv_down(x, k, impl))(x, k)
  np.testing.assert_allclose(down, layers.conv_down(x, k, "flax"), rtol=1e-4, atol=1e-4)
  up = jax.jit(lambda x, k: layers.conv_up(x, k[..., :3, :], impl))(down[..., :3], k)
  np.testing.assert_allclose(up, layers.conv_up(down[..., :3], k[..., :3, :], "flax"), rtol=1e-4, atol=1e-4)


def test_gemm_is_the_default_and_bad_inputs_fail():
  assert layers.DEFAULT_IMPL == "gemm" and layers.ConvDown(4).impl == "gemm"
  with pytest.raises(ValueError, match="impl"):
    layers.conv_down(jnp.zeros((1, 4, 4, 1)), jnp.zeros((4, 4, 1, 2)), "fft")
  with pytest.raises(ValueError, match="even"):
    layers.conv_down(jnp.zeros((1, 5, 4, 1)), jnp.zeros((4, 4, 1, 2)), "gemm")


def test_gemm_bf16_backward_dots_stay_bf16():
  """Every dot of the bf16 gemm step runs natively in bf16 (no operand up-cast to f32, no plain DotThunk)."""
  x, params, g = _problem("down", 2, 16, 8, 16)
  mod = _our_layer("down", 16, "gemm", "bfloat16")
  f = jax.jit(lambda x, p, g: _value_and_grads(mod, x, p, g))
  hlo = f.lower(x, params, g).compile().as_text()
  entry = hlo[hlo.index("ENTRY"):]
  assert " dot(" not in entry  # all products went to the library as canonical bf16 dots
  assert "__ynn_fusion" in hlo
