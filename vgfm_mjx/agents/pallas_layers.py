"""The MLPs of vgfm.py as functions of their Flax parameters, with each hidden layer one Pallas kernel.

Why: the float32 training step is bound by the bytes its kernels move (docs/benchmarks.md). XLA computes a hidden
layer, h = x W + b, u = gelu(h), y = LayerNorm(u), as a GEMM that writes h and then several elementwise and
reduction kernels that read and write (rows, 512) tensors. The kernel here keeps a block of rows on chip from the
GEMM's accumulator through bias, GELU and LayerNorm, and writes y (and for the backward pass x W and LayerNorm's row
statistics). In the backward pass a second kernel turns dy and x W into dh and the column sums of the bias and
LayerNorm gradients in one pass over a block of rows; XLA's GEMMs then give dx and dW.

With `xla_gemm` the product x W stays XLA's (cuBLAS on a GPU) and a Pallas kernel does only the epilogue (bias, GELU
and LayerNorm) over blocks of rows, in one pass that reads x W and writes y. Measured on an H200 (docs/benchmarks.md,
session 56), the fused kernel's 32-row products were far slower than cuBLAS's; this keeps cuBLAS's GEMM and fuses
only what XLA leaves to separate elementwise and reduction kernels.

Values follow flax's nn.Dense, nn.gelu (tanh form) and nn.LayerNorm (epsilon 1e-6, fast variance) op for op; the
matrix product runs at TF32 as XLA's float32 default does on a GPU, so results equal flax's to rounding
(tests/test_agent.py). float32 only. Off a GPU the kernels run in Pallas's interpreter (tests). The output layer
(1 or 5 wide), layers whose width is not a power of two and calls whose row count is not a multiple of the row tile
use plain XLA ops.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

LN_EPSILON = 1e-6  # nn.LayerNorm's default


def _dense(x, kernel, bias):
    """nn.Dense."""
    return jax.lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ()))) + bias


def _ln_stats(u):
    """nn.LayerNorm's row mean and 1/std (fast variance: E[u^2] - E[u]^2, clipped at 0)."""
    mean = u.mean(-1, keepdims=True)
    var = jnp.maximum(0.0, (u * u).mean(-1, keepdims=True) - mean * mean)
    return mean, jax.lax.rsqrt(var + LN_EPSILON)


def _epilogue(h, ln_scale, ln_bias, layer_norm: bool):
    """gelu(h), then LayerNorm when `layer_norm`; with the rows' mean and 1/std (None without LayerNorm)."""
    u = nn.gelu(h)
    if not layer_norm:
        return u, None, None
    mean, rstd = _ln_stats(u)
    return (u - mean) * (rstd * ln_scale) + ln_bias, mean, rstd


def _gelu_derivative(h):
    """d/dh of nn.gelu's tanh form, 0.5 h (1 + tanh(c (h + k h^3)))."""
    c = np.sqrt(2 / np.pi).astype(h.dtype)
    k = np.asarray(0.044715, h.dtype)
    t = jnp.tanh(c * (h + k * h**3))
    return 0.5 * (1.0 + t) + 0.5 * h * (1.0 - t * t) * c * (1.0 + 3.0 * k * h * h)


def _write_epilogue(xw, b_ref, s_ref, lb_ref, out_refs, layer_norm: bool):
    """y = LayerNorm(gelu(xw + b)) (or gelu(xw + b)) into out_refs[0], and the rows' mean and 1/std into the last two
    out_refs when they are there (residuals of a LayerNorm layer)."""
    y, mean, rstd = _epilogue(xw + b_ref[...][None, :], s_ref[...][None, :], lb_ref[...][None, :], layer_norm)
    out_refs[0][...] = y
    if layer_norm and len(out_refs) > 2:
        out_refs[-2][...] = mean[:, 0]
        out_refs[-1][...] = rstd[:, 0]


def _layer_kernel(x_ref, w_ref, b_ref, s_ref, lb_ref, *out_refs, block_k: int, layer_norm: bool):
    """One block of rows: acc = x W over K in steps of block_k, then bias, GELU and LayerNorm on chip. Outputs y,
    and for the backward pass x W and (with LayerNorm) the rows' mean and 1/std."""
    def step(i, acc):
        xk = x_ref[:, pl.ds(i * block_k, block_k)]
        wk = w_ref[pl.ds(i * block_k, block_k), :]
        return acc + jax.lax.dot(xk, wk, preferred_element_type=jnp.float32)

    xw = jax.lax.fori_loop(0, x_ref.shape[1] // block_k, step, jnp.zeros((x_ref.shape[0], w_ref.shape[1]), jnp.float32))
    _write_epilogue(xw, b_ref, s_ref, lb_ref, out_refs, layer_norm)
    if len(out_refs) > 1:
        out_refs[1][...] = xw


def _epilogue_kernel(xw_ref, b_ref, s_ref, lb_ref, *out_refs, layer_norm: bool):
    """One block of rows of x W (XLA's GEMM): bias, GELU and LayerNorm. Outputs y and, with LayerNorm and residuals,
    the rows' mean and 1/std."""
    _write_epilogue(xw_ref[...], b_ref, s_ref, lb_ref, out_refs, layer_norm)


def _ln_backward_kernel(dy_ref, xw_ref, b_ref, s_ref, mean_ref, rstd_ref, dh_ref, d_scale_ref, d_ln_bias_ref,
                        d_bias_ref):
    """One block of rows of a LayerNorm layer's backward pass: dh from dy and h = x W + b (u recomputed, the
    statistics saved by the forward pass), and this block's column sums of the scale, LayerNorm-bias and bias
    gradients."""
    dy, h = dy_ref[...], xw_ref[...] + b_ref[...][None, :]
    mean, rstd = mean_ref[...][:, None], rstd_ref[...][:, None]
    xhat = (nn.gelu(h) - mean) * rstd
    g = dy * s_ref[...][None, :]
    du = rstd * (g - g.mean(-1, keepdims=True) - xhat * (g * xhat).mean(-1, keepdims=True))
    dh = du * _gelu_derivative(h)
    dh_ref[...] = dh
    d_scale_ref[...] = (dy * xhat).sum(0, keepdims=True)
    d_ln_bias_ref[...] = dy.sum(0, keepdims=True)
    d_bias_ref[...] = dh.sum(0, keepdims=True)


def _on_gpu() -> bool:
    """Compiling for a GPU: the default backend, or the abstract device of an ahead-of-time lowering."""
    device = jax.sharding.get_abstract_mesh().abstract_device
    return (device.platform if device is not None else jax.default_backend()) == 'gpu'


def _pallas(kernel, grid: int, in_specs, out_specs, out_shape, num_warps: int, name: str):
    gpu = _on_gpu()
    return pl.pallas_call(kernel, grid=(grid,), in_specs=in_specs, out_specs=out_specs, out_shape=out_shape,
                          compiler_params=plgpu.CompilerParams(num_warps=num_warps) if gpu else None,
                          interpret=not gpu, name=name)


def _layer_call(x, kernel, bias, ln_scale, ln_bias, layer_norm: bool, tiles: tuple[int, int, int], residuals: bool,
                xla_gemm: bool):
    """(y, x W) and with LayerNorm and residuals also the rows' (mean, 1/std), of a hidden layer on 2-d x through
    the Pallas kernel, or XLA's GEMM and the epilogue kernel (xla_gemm); vmap adds grid axes."""
    block_m, block_k, num_warps = tiles
    rows, k = x.shape
    n = kernel.shape[1]
    vector = pl.BlockSpec((n,), lambda i: (0,))
    block, stat = pl.BlockSpec((block_m, n), lambda i: (i, 0)), pl.BlockSpec((block_m,), lambda i: (i,))
    shape, stat_shape = jax.ShapeDtypeStruct((rows, n), jnp.float32), jax.ShapeDtypeStruct((rows,), jnp.float32)
    stats = [(stat, stat_shape)] * 2 if residuals and layer_norm else []
    if xla_gemm:
        xw = jax.lax.dot_general(x, kernel, (((1,), (0,)), ((), ())))
        outs = [(block, shape)] + stats
        y, *stat_values = _pallas(functools.partial(_epilogue_kernel, layer_norm=layer_norm), rows // block_m,
                                  [block, vector, vector, vector], [o[0] for o in outs], [o[1] for o in outs],
                                  num_warps, 'hidden_layer_epilogue')(xw, bias, ln_scale, ln_bias)
        return (y, xw, *stat_values)
    outs = [(block, shape)] + ([(block, shape)] if residuals else []) + stats
    return tuple(_pallas(functools.partial(_layer_kernel, block_k=block_k, layer_norm=layer_norm), rows // block_m,
                         [pl.BlockSpec((block_m, k), lambda i: (i, 0)), pl.BlockSpec((k, n), lambda i: (0, 0)),
                          vector, vector, vector],
                         [o[0] for o in outs], [o[1] for o in outs], num_warps, 'hidden_layer')(
        x, kernel, bias, ln_scale, ln_bias))


def _ln_backward_call(dy, xw, bias, ln_scale, mean, rstd, tiles: tuple[int, int, int]):
    """(dh, d_scale, d_ln_bias, d_bias) of a LayerNorm layer through the backward kernel."""
    block_m, _, num_warps = tiles
    rows, n = dy.shape
    blocks = rows // block_m
    block, stat = pl.BlockSpec((block_m, n), lambda i: (i, 0)), pl.BlockSpec((block_m,), lambda i: (i,))
    partial, partial_shape = pl.BlockSpec((1, n), lambda i: (i, 0)), jax.ShapeDtypeStruct((blocks, n), jnp.float32)
    vector = pl.BlockSpec((n,), lambda i: (0,))
    dh, *partials = _pallas(_ln_backward_kernel, blocks, [block, block, vector, vector, stat, stat],
                            [block] + [partial] * 3, [jax.ShapeDtypeStruct((rows, n), jnp.float32)] + [partial_shape] * 3,
                            num_warps, 'hidden_layer_backward')(dy, xw, bias, ln_scale, mean, rstd)
    return (dh, *(p.sum(0) for p in partials))


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6, 7))
def hidden_layer(x, kernel, bias, ln_scale, ln_bias, layer_norm: bool, tiles: tuple[int, int, int], xla_gemm: bool):
    """gelu(x W + b), then LayerNorm when `layer_norm` (ln_scale and ln_bias are then unused), for 2-d x."""
    return _layer_call(x, kernel, bias, ln_scale, ln_bias, layer_norm, tiles, False, xla_gemm)[0]


def _hidden_layer_fwd(x, kernel, bias, ln_scale, ln_bias, layer_norm, tiles, xla_gemm):
    y, xw, *stats = _layer_call(x, kernel, bias, ln_scale, ln_bias, layer_norm, tiles, True, xla_gemm)
    return y, (x, kernel, xw, bias, ln_scale, *stats)


def _hidden_layer_bwd(layer_norm, tiles, xla_gemm, residuals, dy):
    x, kernel, xw, bias, ln_scale, *stats = residuals
    if layer_norm:
        dh, d_scale, d_ln_bias, d_bias = _ln_backward_call(dy, xw, bias, ln_scale, *stats, tiles)
    else:  # XLA fuses this product into the two GEMMs that read dh
        dh = dy * _gelu_derivative(xw + bias)
        d_scale, d_ln_bias, d_bias = jnp.zeros_like(ln_scale), jnp.zeros_like(ln_scale), dh.sum(0)
    return dh @ kernel.T, x.T @ dh, d_bias, d_scale, d_ln_bias


hidden_layer.defvjp(_hidden_layer_fwd, _hidden_layer_bwd)


def _power_of_two(n: int) -> bool:
    return n > 0 and n & (n - 1) == 0


def mlp_apply(params, x, depth: int, layer_norm: bool, tiles: tuple[int, int, int], xla_gemm: bool = False):
    """vgfm.MLP(..., dtype='float32').apply({'params': params}, x), its hidden layers through hidden_layer where
    x is 2-d with rows a multiple of the row tile and the layer's width a power of two (Pallas's Triton lowering
    takes only power-of-two blocks; other layers are plain XLA ops). For the fused kernel the input is padded with
    zero columns, and the kernel with zero rows, to a power of two at least the K tile."""
    block_m, block_k, _ = tiles
    for i in range(depth):
        dense = params[f'Dense_{i}']
        ln = params[f'LayerNorm_{i}'] if layer_norm else {'scale': jnp.ones_like(dense['bias']),
                                                          'bias': jnp.zeros_like(dense['bias'])}
        if x.ndim == 2 and x.shape[0] % block_m == 0 and _power_of_two(dense['kernel'].shape[1]):
            k = x.shape[1]
            pad = 0 if xla_gemm else max(block_k, 1 << (k - 1).bit_length()) - k
            x_in, kernel = jnp.pad(x, ((0, 0), (0, pad))), jnp.pad(dense['kernel'], ((0, pad), (0, 0)))
            x = hidden_layer(x_in, kernel, dense['bias'], ln['scale'], ln['bias'], layer_norm, tiles, xla_gemm)
        else:
            x = _epilogue(_dense(x, dense['kernel'], dense['bias']), ln['scale'], ln['bias'], layer_norm)[0]
    last = params[f'Dense_{depth}']
    return _dense(x, last['kernel'], last['bias'])
