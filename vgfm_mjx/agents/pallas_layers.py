"""The MLPs of vgfm.py as functions of their Flax parameters, with each 512-wide hidden layer one Pallas kernel.

Why: the float32 training step is bound by the bytes its kernels move (docs/benchmarks.md). XLA computes a hidden
layer, h = x W + b, u = gelu(h), y = LayerNorm(u), as a GEMM that writes h and then several elementwise and
reduction kernels that read and write (rows, 512) tensors. The kernel here keeps a block of rows on chip from the
GEMM's accumulator through bias, GELU and LayerNorm, and writes y (and h, the one residual its backward pass needs).
The backward pass is XLA code written by hand: it recomputes u and LayerNorm's statistics from h.

Values follow flax's nn.Dense, nn.gelu (tanh form) and nn.LayerNorm (epsilon 1e-6, fast variance) op for op; the
matrix product runs at TF32 as XLA's float32 default does on a GPU, so results equal flax's to rounding
(tests/test_agent.py). float32 only. Off a GPU the kernels run in Pallas's interpreter (tests); layers that do not
fit the tiles (the input and output layers, row counts not a multiple of the row tile) use plain XLA ops.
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
    u = nn.gelu(h)
    if not layer_norm:
        return u
    mean, rstd = _ln_stats(u)
    return (u - mean) * (rstd * ln_scale) + ln_bias


def _gelu_derivative(h):
    """d/dh of nn.gelu's tanh form, 0.5 h (1 + tanh(c (h + k h^3)))."""
    c = np.sqrt(2 / np.pi).astype(h.dtype)
    k = np.asarray(0.044715, h.dtype)
    t = jnp.tanh(c * (h + k * h**3))
    return 0.5 * (1.0 + t) + 0.5 * h * (1.0 - t * t) * c * (1.0 + 3.0 * k * h * h)


def _layer_kernel(x_ref, w_ref, b_ref, s_ref, lb_ref, *out_refs, block_k: int, layer_norm: bool):
    """One block of rows: acc = x W over K in steps of block_k, then bias, GELU and LayerNorm on chip."""
    def step(i, acc):
        xk = x_ref[:, pl.ds(i * block_k, block_k)]
        wk = w_ref[pl.ds(i * block_k, block_k), :]
        return acc + jax.lax.dot(xk, wk, preferred_element_type=jnp.float32)

    acc = jnp.zeros((x_ref.shape[0], w_ref.shape[1]), jnp.float32)
    h = jax.lax.fori_loop(0, x_ref.shape[1] // block_k, step, acc) + b_ref[...][None, :]
    out_refs[0][...] = _epilogue(h, s_ref[...][None, :], lb_ref[...][None, :], layer_norm)
    if len(out_refs) > 1:
        out_refs[1][...] = h


def _on_gpu() -> bool:
    """Compiling for a GPU: the default backend, or the abstract device of an ahead-of-time lowering."""
    device = jax.sharding.get_abstract_mesh().abstract_device
    return (device.platform if device is not None else jax.default_backend()) == 'gpu'


def _layer_call(x, kernel, bias, ln_scale, ln_bias, layer_norm: bool, tiles: tuple[int, int, int], with_h: bool):
    """y (and h) of a hidden layer on 2-d x through the Pallas kernel; vmap adds grid axes."""
    block_m, block_k, num_warps = tiles
    rows, k = x.shape
    n = kernel.shape[1]
    vector = pl.BlockSpec((n,), lambda i: (0,))
    row_block = pl.BlockSpec((block_m, n), lambda i: (i, 0))
    outs = 2 if with_h else 1
    gpu = _on_gpu()
    return pl.pallas_call(
        functools.partial(_layer_kernel, block_k=block_k, layer_norm=layer_norm),
        grid=(rows // block_m,),
        in_specs=[pl.BlockSpec((block_m, k), lambda i: (i, 0)), pl.BlockSpec((k, n), lambda i: (0, 0)),
                  vector, vector, vector],
        out_specs=[row_block] * outs,
        out_shape=[jax.ShapeDtypeStruct((rows, n), jnp.float32)] * outs,
        compiler_params=plgpu.CompilerParams(num_warps=num_warps) if gpu else None,
        interpret=not gpu,
        name='hidden_layer',
    )(x, kernel, bias, ln_scale, ln_bias)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6))
def hidden_layer(x, kernel, bias, ln_scale, ln_bias, layer_norm: bool, tiles: tuple[int, int, int]):
    """gelu(x W + b), then LayerNorm when `layer_norm` (ln_scale and ln_bias are then unused), for 2-d x."""
    return _layer_call(x, kernel, bias, ln_scale, ln_bias, layer_norm, tiles, with_h=False)[0]


def _hidden_layer_fwd(x, kernel, bias, ln_scale, ln_bias, layer_norm, tiles):
    y, h = _layer_call(x, kernel, bias, ln_scale, ln_bias, layer_norm, tiles, with_h=True)
    return y, (x, kernel, h, ln_scale)


def _hidden_layer_bwd(layer_norm, tiles, residuals, dy):
    x, kernel, h, ln_scale = residuals
    u = nn.gelu(h)
    if layer_norm:
        mean, rstd = _ln_stats(u)
        xhat = (u - mean) * rstd
        g = dy * ln_scale
        du = rstd * (g - g.mean(-1, keepdims=True) - xhat * (g * xhat).mean(-1, keepdims=True))
        d_scale, d_ln_bias = (dy * xhat).sum(0), dy.sum(0)
    else:
        du, d_scale, d_ln_bias = dy, jnp.zeros_like(ln_scale), jnp.zeros_like(ln_scale)
    dh = du * _gelu_derivative(h)
    return dh @ kernel.T, x.T @ dh, dh.sum(0), d_scale, d_ln_bias


hidden_layer.defvjp(_hidden_layer_fwd, _hidden_layer_bwd)


def mlp_apply(params, x, depth: int, layer_norm: bool, tiles: tuple[int, int, int]):
    """vgfm.MLP(..., dtype='float32').apply({'params': params}, x), its hidden layers through hidden_layer where
    they fit the tiles (input width a multiple of the K tile, 2-d x with rows a multiple of the row tile)."""
    block_m, block_k, _ = tiles
    for i in range(depth):
        dense = params[f'Dense_{i}']
        ln = params[f'LayerNorm_{i}'] if layer_norm else {'scale': jnp.ones_like(dense['bias']),
                                                          'bias': jnp.zeros_like(dense['bias'])}
        if x.ndim == 2 and x.shape[0] % block_m == 0 and x.shape[1] % block_k == 0:
            x = hidden_layer(x, dense['kernel'], dense['bias'], ln['scale'], ln['bias'], layer_norm, tiles)
        else:
            x = _epilogue(_dense(x, dense['kernel'], dense['bias']), ln['scale'], ln['bias'], layer_norm)
    last = params[f'Dense_{depth}']
    return _dense(x, last['kernel'], last['bias'])
