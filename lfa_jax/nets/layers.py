"""Stride-2 convolutions of the encoder and decoder, in three implementations.

`ConvDown` is a 4x4 convolution with stride 2 and padding 1 (H -> H/2).
`ConvUp` is flax's `nn.ConvTranspose(features, (4, 4), strides=(2, 2),
padding=((2, 2), (2, 2)))` (H -> 2H), the paper's transposed convolution.
All hold the same parameters as the flax layers (`kernel` [4, 4, Cin, Cout]
and `bias` [Cout]), so any implementation runs the others' weights.

impl='flax' lowers to XLA's strided / dilated convolutions. On XLA CPU their
gradients are slow: a dilated convolution's weight gradient takes seconds per
layer at batch 64.

impl='matmul' computes the same function as plain matrix products and leaves
the gradients to autodiff:

* ConvDown: pad by 1, space-to-depth by 2, then a 2x2 stride-1 convolution,
  written as four shifted slices concatenated on channels (im2col) and one
  matmul with the kernel re-ordered to [16 Cin, Cout].
* ConvUp: each of the four output phases (row parity, column parity) is a 2x2
  stride-1 convolution of the input padded by 1, again one im2col matmul per
  phase, with the phases interleaved by depth-to-space.

impl='gemm' (the default) is the same function again, with a hand-written VJP
so that every product, forward and backward, is a canonical row-major
[M, K] @ [K, N] matrix product. That matters on XLA CPU (jaxlib 0.10), which
hands dots to YNNPACK:

* YNNPACK takes a bfloat16 x bfloat16 -> float32 dot natively only in that
  canonical form, with both operands laid out row-major. Any other dot (a
  transposed operand, `g @ w.T`, `p.T @ g`, or a bfloat16 result) is
  up-cast: XLA converts both bfloat16 operands to float32, a full extra pass
  over each, and runs the float32 kernel. Autodiff of the 'matmul' path makes
  exactly such dots in the backward pass, which is why its bfloat16 mode was
  slower than float32. A transposed operand becomes row-major only when a real
  reshape follows the transpose, so the code below writes e.g.
  `g.transpose(3, 0, 1, 2).reshape(cout, m)`.
* XLA CPU runs a concatenate on the channel axis at a third of the speed of a
  stack on axis -2 followed by a reshape (same values); im2col here is a stack.
* XLA CPU computes every bfloat16 op except dots in float32: FloatNormalization
  wraps pads, slices and concatenates in converts, and a materialized pad of a
  bfloat16 array is float32 in memory. The im2col code therefore moves the
  bfloat16 values as uint16 bits (`lax.bitcast_convert_type`), which XLA leaves
  alone, and bitcasts back right before the dot (1.09x on the step).
* Weight gradients in bfloat16 are computed transposed, dW^T = G^T @ P (G^T
  is a small transpose of the output gradient; P^T would be a large one),
  behind an optimization barrier: without it XLA folds the final small
  transpose back into the dot, which then fails at run time in bfloat16
  ("Unsupported element type for DotThunk"). In float32 the dot library takes
  the product that contracts the rows of G and P directly, with no transpose:
  on a CPU without native bf16 (2-core AMD EPYC, AVX2) the canonical form made
  the float32 weight-gradient dots of the 48x48 layers 2 to 3x slower, and the
  whole representation update 1.1x slower.

The 'gemm' formulations:

* ConvDown forward: im2col of the padded input viewed as [B, H/2+1, 2, W/2+1,
  2 Cin], so that each of the 8 pieces is a plain slice with a 2 Cin
  contiguous minor run; patches P [M, 16 Cin] in (ky, kx, c) order, out = P @
  kernel.reshape(16 Cin, Cout). Backward: dW^T = G^T @ P (P is kept from the
  forward pass); dX is a transposed convolution of G, computed like ConvUp's
  forward below.
* ConvUp forward: a 2x2 stride-1 convolution on the (H+1) x (W+1) grid of 2x2
  output blocks: im2col of the input padded by 1 (4 shifted slices) times a
  [4 Cin, 4 Cout] kernel gives the output in space-to-depth order, one
  depth-to-space and a crop by one pixel give the result. No output-side
  shift-and-add (an earlier variant's four shifted partial outputs were each
  written to memory before being summed). The border blocks cost (H+1)(W+1) /
  HW extra FLOPs (36% on the 6x6 layer, 4% on the 48x48 one).
  Backward: G's im2col (the ConvDown patches of G), dX = P_G @ K^T with a
  16 Cout contraction, dW = X^T @ P_G.

`dtype` is the compute dtype of the products: activations, kernels and (in
'gemm') the incoming gradient are cast to it, products accumulate and return
float32, params and bias stay float32. With bfloat16 the backward products of
'gemm' are bfloat16 x bfloat16 -> float32 too, as in the usual mixed-precision
recipe, where autodiff of 'matmul' ran them in float32 after up-casting.

Measured with `python bin/bench_layers.py` (see its docstring for the numbers
and for what lost: XLA dot-library flags, split weight-gradient dots, output-
side ConvUp, float32 first/last layers).
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

# The conv implementations are the values of net.conv_impl (`config.CONV_IMPLS`); `IMPLS` here.
from lfa_jax.config import CONV_IMPLS as IMPLS

_DN = ("NHWC", "HWIO", "NHWC")
DEFAULT_IMPL = "gemm"
_F32 = jnp.float32


def _check_impl(impl: str) -> None:
  if impl not in IMPLS:
    raise ValueError(f"conv impl must be one of {IMPLS}, got {impl!r}")


def space_to_depth(x: jax.Array) -> jax.Array:
  """[B, H, W, C] -> [B, H/2, W/2, 4C], channel order (row, col, c)."""
  b, h, w, c = x.shape
  x = x.reshape(b, h // 2, 2, w // 2, 2, c)
  return x.transpose(0, 1, 3, 2, 4, 5).reshape(b, h // 2, w // 2, 4 * c)


def depth_to_space(x: jax.Array) -> jax.Array:
  """Inverse of `space_to_depth`: [B, H, W, 4C] -> [B, 2H, 2W, C]."""
  b, h, w, c4 = x.shape
  c = c4 // 4
  return x.reshape(b, h, w, 2, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(b, 2 * h, 2 * w, c)


# ----------------------------------------------------------------------------- impl='matmul' (autodiff)


def _conv_down_matmul(x, kernel):
  b, h, w, cin = x.shape
  cout = kernel.shape[-1]
  s = space_to_depth(jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0))))  # [B, H/2+1, W/2+1, 4Cin]
  ho, wo = h // 2, w // 2
  patches = jnp.concatenate([s[:, dy:dy + ho, dx:dx + wo] for dy in (0, 1) for dx in (0, 1)], axis=-1)
  # kernel row ky = 2 * dy + sy: block offset dy, row sy inside the 2x2 block.
  k = kernel.reshape(2, 2, 2, 2, cin, cout).transpose(0, 2, 1, 3, 4, 5).reshape(16 * cin, cout)
  return jnp.dot(patches, k, preferred_element_type=_F32)


def _conv_up_matmul(x, kernel):
  b, h, w, cin = x.shape
  cout = kernel.shape[-1]
  xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
  # Output row 2m + p reads padded input rows m + p + d with kernel row p + 2d, d in {0, 1}.
  rows = []
  for py in (0, 1):
    cols = []
    for px in (0, 1):
      taps = [(py + dy, px + dx) for dy in (0, 1) for dx in (0, 1)]
      patches = jnp.concatenate([xp[:, oy:oy + h, ox:ox + w] for oy, ox in taps], axis=-1)
      k = jnp.concatenate([kernel[py + 2 * dy, px + 2 * dx] for dy in (0, 1) for dx in (0, 1)], axis=0)
      cols.append(jnp.dot(patches, k, preferred_element_type=_F32))
    rows.append(jnp.stack(cols, axis=3))  # [B, H, W, 2(px), Cout]
  y = jnp.stack(rows, axis=2)  # [B, H, 2(py), W, 2(px), Cout]
  return y.reshape(b, 2 * h, 2 * w, cout)


# ----------------------------------------------------------------------------- impl='gemm' (custom VJP)


def _mm(a: jax.Array, b: jax.Array) -> jax.Array:
  """[..., K] @ [K, N] -> float32, always in the canonical (row-major, NN) form."""
  return lax.dot_general(a, b, (((a.ndim - 1,), (0,)), ((), ())), preferred_element_type=_F32)


def _rows_t_mm(a4: jax.Array, b: jax.Array) -> jax.Array:
  """a^T @ b -> float32, for a4 [B, H, W, A] (a = a4 as [M, A]) and b [M, B]: the weight-gradient product.

  float32: one dot contracting the rows of both operands, which the dot library takes as it is
  (1.1x on the float32 representation update over the bfloat16 form below, on a 2-core AVX2 EPYC).
  bfloat16: (a^T) @ b in the canonical form, a^T made row-major by a transpose of the 4-d array
  and a real reshape, behind an optimization barrier (module docstring).
  """
  m = a4.shape[0] * a4.shape[1] * a4.shape[2]
  if a4.dtype == _F32:
    return lax.dot_general(a4.reshape(m, -1), b, (((0,), (0,)), ((), ())), preferred_element_type=_F32)
  at = a4.transpose(3, 0, 1, 2).reshape(a4.shape[3], m)
  return lax.optimization_barrier(_mm(at, b))


def _stack_last(xs):
  """`jnp.concatenate(xs, -1)` for equal-shaped xs, written as a stack on axis -2 (faster on XLA CPU)."""
  y = jnp.stack(xs, axis=-2)
  return y.reshape(*y.shape[:-2], y.shape[-2] * y.shape[-1])


def _as_bits(x):
  """bf16 -> uint16 with the same bits. XLA CPU runs every bf16 op but dots in f32 (FloatNormalization up-casts
  pads, slices and concatenates and materializes their f32 results); integer data movement stays 16-bit."""
  return lax.bitcast_convert_type(x, jnp.uint16) if x.dtype == jnp.bfloat16 else x


def _from_bits(x, dtype):
  return lax.bitcast_convert_type(x, dtype) if x.dtype == jnp.uint16 else x


def _down_patches(x):
  """im2col for conv_down: [B, H, W, C] -> [B, H/2, W/2, 16C], K order (ky, kx, c)."""
  b, h, w, c = x.shape
  ho, wo = h // 2, w // 2
  dtype, x = x.dtype, _as_bits(x)
  # Padded row 2i + ky, ky = 2 dy + sy, is block row i + dy, row sy; padded columns 2j + kx, kx = 2 dx + sx,
  # are the 2C contiguous values of column block j + dx.
  xr = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0))).reshape(b, ho + 1, 2, wo + 1, 2 * c)
  p = _stack_last([xr[:, dy:dy + ho, sy, dx:dx + wo] for dy in (0, 1) for sy in (0, 1) for dx in (0, 1)])
  return _from_bits(p, dtype)


def _up_patches(x):
  """im2col for conv_up: the 2x2 neighbourhoods of the input padded by 1, [B, H+1, W+1, 4C], K order (dy, dx, c)."""
  b, h, w, c = x.shape
  dtype, x = x.dtype, _as_bits(x)
  xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
  p = _stack_last([xp[:, 1 - dy:2 - dy + h, 1 - dx:2 - dx + w] for dy in (0, 1) for dx in (0, 1)])
  return _from_bits(p, dtype)


def _up_kernel(kernel):
  """ConvTranspose kernel [4, 4, Cin, Cout] -> [4 Cin (dy, dx, c), 4 Cout (sy, sx, c)] of the block-grid conv.

  Output pixel (2I + sy - 1, 2J + sx - 1) of block (I, J) reads input (I - dy, J - dx) through kernel tap
  (3 - 2 dy - sy, 3 - 2 dx - sx).
  """
  cin, cout = kernel.shape[2:]
  kf = kernel[::-1, ::-1].reshape(2, 2, 2, 2, cin, cout)  # (dy, sy, dx, sx, cin, cout)
  return kf.transpose(0, 2, 4, 1, 3, 5).reshape(4 * cin, 4 * cout)


def _up_apply(x, kernel):
  """The transposed convolution of `conv_up`, computed as a block-grid conv; x and kernel in the compute dtype."""
  y = _mm(_up_patches(x), _up_kernel(kernel))  # [B, H+1, W+1, 4Cout]
  return depth_to_space(y)[:, 1:-1, 1:-1]


def _gemm_down_fwd(dtype, x, kernel):
  cin, cout = kernel.shape[2:]
  p = _down_patches(x.astype(dtype))
  k = kernel.astype(dtype)
  return _mm(p, k.reshape(16 * cin, cout)), (p, k, jnp.zeros((0,), x.dtype))


def _gemm_down_bwd(dtype, res, g):
  p, k, x_dtype = res
  b, ho, wo, _ = p.shape
  cin, cout = k.shape[2:]
  m = b * ho * wo
  g = g.astype(dtype)
  dkt = _rows_t_mm(g, p.reshape(m, 16 * cin))  # [Cout, 16Cin]
  dk = dkt.T.reshape(4, 4, cin, cout)
  # conv_down's input gradient is the ConvTranspose of g with the kernel flipped and in/out swapped.
  dx = _up_apply(g, k[::-1, ::-1].transpose(0, 1, 3, 2))
  return dx.astype(x_dtype.dtype), dk


def _gemm_up_fwd(dtype, x, kernel):
  xc, k = x.astype(dtype), kernel.astype(dtype)
  return _up_apply(xc, k), (xc, k, jnp.zeros((0,), x.dtype))


def _gemm_up_bwd(dtype, res, g):
  x, k, x_dtype = res
  b, h, w, cin = x.shape
  cout = k.shape[-1]
  m = b * h * w
  # conv_up(x, k) is the transpose of conv_down(., kf) with kf = k flipped and in/out swapped, so its input
  # gradient is conv_down(g, kf): im2col of g, [M, 16Cout] in (ky, kx, c) order.
  pg = _down_patches(g.astype(dtype))
  kf_t = k[::-1, ::-1].transpose(0, 1, 3, 2).reshape(16 * cout, cin)
  dx = _mm(pg, kf_t)
  dkf = _rows_t_mm(x, pg.reshape(m, 16 * cout))  # [Cin, 16Cout]
  dk = dkf.reshape(cin, 4, 4, cout).transpose(1, 2, 0, 3)[::-1, ::-1]
  return dx.astype(x_dtype.dtype), dk


@functools.lru_cache(maxsize=None)
def _gemm_op(kind: str, dtype_name: str):
  dtype = jnp.dtype(dtype_name)
  if kind == "down":
    fwd, bwd = _gemm_down_fwd, _gemm_down_bwd
  else:
    fwd, bwd = _gemm_up_fwd, _gemm_up_bwd
  op = jax.custom_vjp(lambda x, kernel: fwd(dtype, x, kernel)[0])
  op.defvjp(lambda x, kernel: fwd(dtype, x, kernel), lambda res, g: bwd(dtype, res, g))
  return op


# ----------------------------------------------------------------------------- public functions


def conv_down(x: jax.Array, kernel: jax.Array, impl: str = DEFAULT_IMPL, dtype: Any = jnp.float32) -> jax.Array:
  """4x4 / stride 2 / padding 1 convolution without bias. x [B, H, W, Cin], H and W even; float32 result."""
  _check_impl(impl)
  if impl != "flax" and (x.shape[1] % 2 or x.shape[2] % 2):
    raise ValueError(f"conv_down impl {impl!r} needs even H and W, got {x.shape}")
  if impl == "gemm":
    return _gemm_op("down", jnp.dtype(dtype).name)(x, kernel)
  x, kernel = x.astype(dtype), kernel.astype(dtype)
  if impl == "flax":
    return jax.lax.conv_general_dilated(
        x, kernel, (2, 2), ((1, 1), (1, 1)), dimension_numbers=_DN, preferred_element_type=jnp.float32)
  return _conv_down_matmul(x, kernel)


def conv_up(x: jax.Array, kernel: jax.Array, impl: str = DEFAULT_IMPL, dtype: Any = jnp.float32) -> jax.Array:
  """flax's ConvTranspose(k=4, s=2, padding=((2,2),(2,2))) without bias. [B, H, W, Cin] -> [B, 2H, 2W, Cout]."""
  _check_impl(impl)
  if impl == "gemm":
    return _gemm_op("up", jnp.dtype(dtype).name)(x, kernel)
  x, kernel = x.astype(dtype), kernel.astype(dtype)
  if impl == "flax":
    return jax.lax.conv_transpose(
        x, kernel, (2, 2), ((2, 2), (2, 2)), dimension_numbers=_DN, preferred_element_type=jnp.float32)
  return _conv_up_matmul(x, kernel)


class _Conv4x4(nn.Module):
  """A 4x4 / stride-2 layer with bias; `op` is conv_down or conv_up. Params named as flax's."""
  features: int
  impl: str = DEFAULT_IMPL
  dtype: Any = jnp.float32
  op = None  # set by the subclasses

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    kernel = self.param("kernel", nn.initializers.lecun_normal(), (4, 4, x.shape[-1], self.features))
    bias = self.param("bias", nn.initializers.zeros, (self.features,))
    return type(self).op(x, kernel, self.impl, self.dtype) + bias.reshape(1, 1, 1, -1)


class ConvDown(_Conv4x4):
  """Conv 4x4, stride 2, padding 1 (H -> H/2); params as flax's nn.Conv."""
  op = staticmethod(conv_down)


class ConvUp(_Conv4x4):
  """Transposed conv 4x4, stride 2 (H -> 2H); params as flax's nn.ConvTranspose."""
  op = staticmethod(conv_up)
