"""A small fused ReLU MLP (2 or 3 layers) as Warp tile kernels: every activation of a tile of rows stays
in shared memory, nothing but x, y (and dy, dx) goes through global memory.

Widths are fixed at compile time and padded: input <= IN_MAX, hidden <= HIDDEN_MAX, output <= OUT_MAX.
A narrower layer needs no padded copy: tile loads past an array's extent read zeros, stores past it are
dropped, so padded weights, biases and inputs are zero and contribute nothing. Weights are nn.Linear's
[out, in] in the accumulation dtype (the biases' and y's: float32, or float64); they are cast once a
block to the compute dtype (`lo`'s type: float16, float32 or float64), so a matmul reads lo tiles and
accumulates in float32 (float64). Bias, ReLU and the output stay in the accumulation dtype.

Launch with dim (blocks, block_dim): each block walks tiles blk, blk + blocks, ... of TILE rows. The
backward recomputes the forward on chip, then writes dx and the block's partial weight and bias
gradients (summed over its tiles) to row `blk` of the partials arrays [blocks, out, in] and [blocks, out];
the caller sums them over blocks. With `rescale` = 1 (low precision), each layer's gradient is scaled by a
per-tile power of two before the cast to lo, so small gradients do not flush to zero in float16.
"""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})

# Rows a tile (forward, backward). Every tile a kernel names has its own shared memory for the whole
# launch, so the kernels reuse a few named buffers; the backward keeps three activations and the weight
# gradients on chip, hence its shorter tile (float64 at 64 rows would pass the CPU's 256 KiB arena).
TILE = wp.constant(64)
TILE_BWD = wp.constant(32)
IN_MAX = wp.constant(32)       # padded input width
HIDDEN_MAX = wp.constant(64)   # padded hidden width
OUT_MAX = wp.constant(16)      # padded output width
GRAD_TOP = wp.constant(12.0)   # rescale: a tile's largest gradient becomes 2^12 .. 2^13 (float16 max 2^16)


@wp.func
def bias_relu(z: Any, b: Any):
    return wp.max(z + b, type(z)(0.0))


@wp.func
def bias_add(z: Any, b: Any):
    return z + b


@wp.func
def relu_grad(g: Any, a: Any):
    """The gradient through a ReLU, from its output a (positive where the input was; g's type: mixed
    types make the C++ overloads of a generic function ambiguous)."""
    if a > type(a)(0.0):
        return g
    return type(g)(0.0)


@wp.func
def abs_of(g: Any):
    return wp.abs(g)


@wp.func
def grad_scale(m: Any, rescale: int):
    """The power of two that lifts a tile's largest |gradient| m to 2^GRAD_TOP (1 when off, 0 or not finite)."""
    one = type(m)(1.0)
    if rescale == 0 or not (m > type(m)(0.0)) or not wp.isfinite(m):
        return one
    e = wp.clamp(wp.floor(wp.log2(m)), type(m)(-100.0), type(m)(100.0))
    return wp.pow(type(m)(2.0), type(m)(GRAD_TOP) - e)




@wp.kernel
def mlp2_forward(
    x: wp.array2d(dtype=Any),
    w1: wp.array2d(dtype=Any),
    b1: wp.array(dtype=Any),
    w2: wp.array2d(dtype=Any),
    b2: wp.array(dtype=Any),
    lo: Any,
    n_blocks: int,
    y: wp.array2d(dtype=Any),
):
    """y [N, out] = W2 relu(W1 x + b1) + b2, a row each; x [N, <= IN_MAX] (any float dtype)."""
    blk, _lane = wp.tid()
    k1 = wp.tile_zeros(shape=(HIDDEN_MAX, IN_MAX), dtype=type(lo), storage="shared")
    k2 = wp.tile_zeros(shape=(OUT_MAX, HIDDEN_MAX), dtype=type(lo), storage="shared")
    wp.tile_assign(k1, wp.tile_load(w1, shape=(HIDDEN_MAX, IN_MAX)))
    wp.tile_assign(k2, wp.tile_load(w2, shape=(OUT_MAX, HIDDEN_MAX)))
    c1 = wp.tile_broadcast(wp.tile_reshape(wp.tile_load(b1, shape=HIDDEN_MAX), shape=(1, HIDDEN_MAX)),
                           shape=(TILE, HIDDEN_MAX))
    c2 = wp.tile_broadcast(wp.tile_reshape(wp.tile_load(b2, shape=OUT_MAX), shape=(1, OUT_MAX)),
                           shape=(TILE, OUT_MAX))
    a0 = wp.tile_zeros(shape=(TILE, IN_MAX), dtype=type(lo), storage="shared")
    h = wp.tile_zeros(shape=(TILE, HIDDEN_MAX), dtype=type(lo), storage="shared")
    z = wp.tile_zeros(shape=(TILE, HIDDEN_MAX), dtype=b1.dtype, storage="shared")
    zo = wp.tile_zeros(shape=(TILE, OUT_MAX), dtype=b1.dtype, storage="shared")
    n_tiles = (x.shape[0] + TILE - 1) / TILE
    for t in range(blk, n_tiles, n_blocks):
        wp.tile_assign(a0, wp.tile_load(x, shape=(TILE, IN_MAX), offset=(t * TILE, 0)))
        wp.tile_matmul(a0, wp.tile_transpose(k1), z, alpha=1.0, beta=0.0)
        wp.tile_assign(h, wp.tile_map(bias_relu, z, c1))
        wp.tile_matmul(h, wp.tile_transpose(k2), zo, alpha=1.0, beta=0.0)
        wp.tile_store(y, wp.tile_map(bias_add, zo, c2), offset=(t * TILE, 0))


@wp.kernel
def mlp3_forward(
    x: wp.array2d(dtype=Any),
    w1: wp.array2d(dtype=Any),
    b1: wp.array(dtype=Any),
    w2: wp.array2d(dtype=Any),
    b2: wp.array(dtype=Any),
    w3: wp.array2d(dtype=Any),
    b3: wp.array(dtype=Any),
    lo: Any,
    n_blocks: int,
    y: wp.array2d(dtype=Any),
):
    """y [N, out] = W3 relu(W2 relu(W1 x + b1) + b2) + b3, a row each."""
    blk, _lane = wp.tid()
    k1 = wp.tile_zeros(shape=(HIDDEN_MAX, IN_MAX), dtype=type(lo), storage="shared")
    k2 = wp.tile_zeros(shape=(HIDDEN_MAX, HIDDEN_MAX), dtype=type(lo), storage="shared")
    k3 = wp.tile_zeros(shape=(OUT_MAX, HIDDEN_MAX), dtype=type(lo), storage="shared")
    wp.tile_assign(k1, wp.tile_load(w1, shape=(HIDDEN_MAX, IN_MAX)))
    wp.tile_assign(k2, wp.tile_load(w2, shape=(HIDDEN_MAX, HIDDEN_MAX)))
    wp.tile_assign(k3, wp.tile_load(w3, shape=(OUT_MAX, HIDDEN_MAX)))
    c1 = wp.tile_broadcast(wp.tile_reshape(wp.tile_load(b1, shape=HIDDEN_MAX), shape=(1, HIDDEN_MAX)),
                           shape=(TILE, HIDDEN_MAX))
    c2 = wp.tile_broadcast(wp.tile_reshape(wp.tile_load(b2, shape=HIDDEN_MAX), shape=(1, HIDDEN_MAX)),
                           shape=(TILE, HIDDEN_MAX))
    c3 = wp.tile_broadcast(wp.tile_reshape(wp.tile_load(b3, shape=OUT_MAX), shape=(1, OUT_MAX)),
                           shape=(TILE, OUT_MAX))
    a0 = wp.tile_zeros(shape=(TILE, IN_MAX), dtype=type(lo), storage="shared")
    h = wp.tile_zeros(shape=(TILE, HIDDEN_MAX), dtype=type(lo), storage="shared")
    z = wp.tile_zeros(shape=(TILE, HIDDEN_MAX), dtype=b1.dtype, storage="shared")
    zo = wp.tile_zeros(shape=(TILE, OUT_MAX), dtype=b1.dtype, storage="shared")
    n_tiles = (x.shape[0] + TILE - 1) / TILE
    for t in range(blk, n_tiles, n_blocks):
        wp.tile_assign(a0, wp.tile_load(x, shape=(TILE, IN_MAX), offset=(t * TILE, 0)))
        wp.tile_matmul(a0, wp.tile_transpose(k1), z, alpha=1.0, beta=0.0)
        wp.tile_assign(h, wp.tile_map(bias_relu, z, c1))
        wp.tile_matmul(h, wp.tile_transpose(k2), z, alpha=1.0, beta=0.0)
        wp.tile_assign(h, wp.tile_map(bias_relu, z, c2))  # the matmul has read h: reuse it
        wp.tile_matmul(h, wp.tile_transpose(k3), zo, alpha=1.0, beta=0.0)
        wp.tile_store(y, wp.tile_map(bias_add, zo, c3), offset=(t * TILE, 0))


@wp.kernel
def mlp2_backward(
    x: wp.array2d(dtype=Any),
    w1: wp.array2d(dtype=Any),
    b1: wp.array(dtype=Any),
    w2: wp.array2d(dtype=Any),
    b2: wp.array(dtype=Any),
    dy: wp.array2d(dtype=Any),
    lo: Any,
    n_blocks: int,
    rescale: int,
    want_dx: int,
    dx: wp.array2d(dtype=Any),
    dw1: wp.array3d(dtype=Any),
    db1: wp.array2d(dtype=Any),
    dw2: wp.array3d(dtype=Any),
    db2: wp.array2d(dtype=Any),
):
    """dx [N, in] (x's dtype; written when want_dx) and this block's partial sums dw_l[blk], db_l[blk]
    (the biases' dtype) from dy [N, out] (any float dtype)."""
    blk, _lane = wp.tid()
    k1 = wp.tile_zeros(shape=(HIDDEN_MAX, IN_MAX), dtype=type(lo), storage="shared")
    k2 = wp.tile_zeros(shape=(OUT_MAX, HIDDEN_MAX), dtype=type(lo), storage="shared")
    wp.tile_assign(k1, wp.tile_load(w1, shape=(HIDDEN_MAX, IN_MAX)))
    wp.tile_assign(k2, wp.tile_load(w2, shape=(OUT_MAX, HIDDEN_MAX)))
    c1 = wp.tile_broadcast(wp.tile_reshape(wp.tile_load(b1, shape=HIDDEN_MAX), shape=(1, HIDDEN_MAX)),
                           shape=(TILE_BWD, HIDDEN_MAX))
    gw1 = wp.tile_zeros(shape=(HIDDEN_MAX, IN_MAX), dtype=b1.dtype, storage="shared")
    gw2 = wp.tile_zeros(shape=(OUT_MAX, HIDDEN_MAX), dtype=b1.dtype, storage="shared")
    gb1 = wp.tile_zeros(shape=HIDDEN_MAX, dtype=b1.dtype)
    gb2 = wp.tile_zeros(shape=OUT_MAX, dtype=b1.dtype)
    a0 = wp.tile_zeros(shape=(TILE_BWD, IN_MAX), dtype=type(lo), storage="shared")
    a1 = wp.tile_zeros(shape=(TILE_BWD, HIDDEN_MAX), dtype=type(lo), storage="shared")
    z = wp.tile_zeros(shape=(TILE_BWD, HIDDEN_MAX), dtype=b1.dtype, storage="shared")
    g = wp.tile_zeros(shape=(TILE_BWD, HIDDEN_MAX), dtype=type(lo), storage="shared")
    go = wp.tile_zeros(shape=(TILE_BWD, OUT_MAX), dtype=type(lo), storage="shared")
    d0 = wp.tile_zeros(shape=(TILE_BWD, IN_MAX), dtype=b1.dtype, storage="shared")
    n_tiles = (x.shape[0] + TILE_BWD - 1) / TILE_BWD
    for t in range(blk, n_tiles, n_blocks):
        row = t * TILE_BWD
        wp.tile_assign(a0, wp.tile_load(x, shape=(TILE_BWD, IN_MAX), offset=(row, 0)))
        wp.tile_matmul(a0, wp.tile_transpose(k1), z, alpha=1.0, beta=0.0)
        wp.tile_assign(a1, wp.tile_map(bias_relu, z, c1))
        # output layer: its gradient is dy (rows past N and padded columns read 0)
        g2 = wp.tile_astype(wp.tile_load(dy, shape=(TILE_BWD, OUT_MAX), offset=(row, 0)), b1.dtype)
        s2 = grad_scale(wp.tile_max(wp.tile_map(abs_of, g2))[0], rescale)
        u2 = type(s2)(1.0) / s2
        wp.tile_assign(go, g2 * s2)
        gb2 += wp.tile_sum(g2, axis=0)
        wp.tile_matmul(wp.tile_transpose(go), a1, gw2, alpha=u2)
        wp.tile_matmul(go, k2, z, alpha=u2, beta=0.0)
        # hidden layer
        g1 = wp.tile_map(relu_grad, z, wp.tile_astype(a1, b1.dtype))
        s1 = grad_scale(wp.tile_max(wp.tile_map(abs_of, g1))[0], rescale)
        u1 = type(s1)(1.0) / s1
        wp.tile_assign(g, g1 * s1)
        gb1 += wp.tile_sum(g1, axis=0)
        wp.tile_matmul(wp.tile_transpose(g), a0, gw1, alpha=u1)
        if want_dx != 0:
            wp.tile_matmul(g, k1, d0, alpha=u1, beta=0.0)
            wp.tile_store(dx, wp.tile_astype(d0, dx.dtype), offset=(row, 0))
    wp.tile_store(dw1, wp.tile_reshape(gw1, shape=(1, HIDDEN_MAX, IN_MAX)), offset=(blk, 0, 0))
    wp.tile_store(dw2, wp.tile_reshape(gw2, shape=(1, OUT_MAX, HIDDEN_MAX)), offset=(blk, 0, 0))
    wp.tile_store(db1, wp.tile_reshape(gb1, shape=(1, HIDDEN_MAX)), offset=(blk, 0))
    wp.tile_store(db2, wp.tile_reshape(gb2, shape=(1, OUT_MAX)), offset=(blk, 0))


@wp.kernel
def mlp3_backward(
    x: wp.array2d(dtype=Any),
    w1: wp.array2d(dtype=Any),
    b1: wp.array(dtype=Any),
    w2: wp.array2d(dtype=Any),
    b2: wp.array(dtype=Any),
    w3: wp.array2d(dtype=Any),
    b3: wp.array(dtype=Any),
    dy: wp.array2d(dtype=Any),
    lo: Any,
    n_blocks: int,
    rescale: int,
    want_dx: int,
    dx: wp.array2d(dtype=Any),
    dw1: wp.array3d(dtype=Any),
    db1: wp.array2d(dtype=Any),
    dw2: wp.array3d(dtype=Any),
    db2: wp.array2d(dtype=Any),
    dw3: wp.array3d(dtype=Any),
    db3: wp.array2d(dtype=Any),
):
    """As mlp2_backward, for three layers."""
    blk, _lane = wp.tid()
    k1 = wp.tile_zeros(shape=(HIDDEN_MAX, IN_MAX), dtype=type(lo), storage="shared")
    k2 = wp.tile_zeros(shape=(HIDDEN_MAX, HIDDEN_MAX), dtype=type(lo), storage="shared")
    k3 = wp.tile_zeros(shape=(OUT_MAX, HIDDEN_MAX), dtype=type(lo), storage="shared")
    wp.tile_assign(k1, wp.tile_load(w1, shape=(HIDDEN_MAX, IN_MAX)))
    wp.tile_assign(k2, wp.tile_load(w2, shape=(HIDDEN_MAX, HIDDEN_MAX)))
    wp.tile_assign(k3, wp.tile_load(w3, shape=(OUT_MAX, HIDDEN_MAX)))
    c1 = wp.tile_broadcast(wp.tile_reshape(wp.tile_load(b1, shape=HIDDEN_MAX), shape=(1, HIDDEN_MAX)),
                           shape=(TILE_BWD, HIDDEN_MAX))
    c2 = wp.tile_broadcast(wp.tile_reshape(wp.tile_load(b2, shape=HIDDEN_MAX), shape=(1, HIDDEN_MAX)),
                           shape=(TILE_BWD, HIDDEN_MAX))
    gw1 = wp.tile_zeros(shape=(HIDDEN_MAX, IN_MAX), dtype=b1.dtype, storage="shared")
    gw2 = wp.tile_zeros(shape=(HIDDEN_MAX, HIDDEN_MAX), dtype=b1.dtype, storage="shared")
    gw3 = wp.tile_zeros(shape=(OUT_MAX, HIDDEN_MAX), dtype=b1.dtype, storage="shared")
    gb1 = wp.tile_zeros(shape=HIDDEN_MAX, dtype=b1.dtype)
    gb2 = wp.tile_zeros(shape=HIDDEN_MAX, dtype=b1.dtype)
    gb3 = wp.tile_zeros(shape=OUT_MAX, dtype=b1.dtype)
    a0 = wp.tile_zeros(shape=(TILE_BWD, IN_MAX), dtype=type(lo), storage="shared")
    a1 = wp.tile_zeros(shape=(TILE_BWD, HIDDEN_MAX), dtype=type(lo), storage="shared")
    a2 = wp.tile_zeros(shape=(TILE_BWD, HIDDEN_MAX), dtype=type(lo), storage="shared")
    z = wp.tile_zeros(shape=(TILE_BWD, HIDDEN_MAX), dtype=b1.dtype, storage="shared")
    g = wp.tile_zeros(shape=(TILE_BWD, HIDDEN_MAX), dtype=type(lo), storage="shared")
    go = wp.tile_zeros(shape=(TILE_BWD, OUT_MAX), dtype=type(lo), storage="shared")
    d0 = wp.tile_zeros(shape=(TILE_BWD, IN_MAX), dtype=b1.dtype, storage="shared")
    n_tiles = (x.shape[0] + TILE_BWD - 1) / TILE_BWD
    for t in range(blk, n_tiles, n_blocks):
        row = t * TILE_BWD
        wp.tile_assign(a0, wp.tile_load(x, shape=(TILE_BWD, IN_MAX), offset=(row, 0)))
        wp.tile_matmul(a0, wp.tile_transpose(k1), z, alpha=1.0, beta=0.0)
        wp.tile_assign(a1, wp.tile_map(bias_relu, z, c1))
        wp.tile_matmul(a1, wp.tile_transpose(k2), z, alpha=1.0, beta=0.0)
        wp.tile_assign(a2, wp.tile_map(bias_relu, z, c2))
        # output layer
        g3 = wp.tile_astype(wp.tile_load(dy, shape=(TILE_BWD, OUT_MAX), offset=(row, 0)), b1.dtype)
        s3 = grad_scale(wp.tile_max(wp.tile_map(abs_of, g3))[0], rescale)
        u3 = type(s3)(1.0) / s3
        wp.tile_assign(go, g3 * s3)
        gb3 += wp.tile_sum(g3, axis=0)
        wp.tile_matmul(wp.tile_transpose(go), a2, gw3, alpha=u3)
        wp.tile_matmul(go, k3, z, alpha=u3, beta=0.0)
        # second layer
        g2 = wp.tile_map(relu_grad, z, wp.tile_astype(a2, b1.dtype))
        s2 = grad_scale(wp.tile_max(wp.tile_map(abs_of, g2))[0], rescale)
        u2 = type(s2)(1.0) / s2
        wp.tile_assign(g, g2 * s2)
        gb2 += wp.tile_sum(g2, axis=0)
        wp.tile_matmul(wp.tile_transpose(g), a1, gw2, alpha=u2)
        wp.tile_matmul(g, k2, z, alpha=u2, beta=0.0)
        # first layer
        g1 = wp.tile_map(relu_grad, z, wp.tile_astype(a1, b1.dtype))
        s1 = grad_scale(wp.tile_max(wp.tile_map(abs_of, g1))[0], rescale)
        u1 = type(s1)(1.0) / s1
        wp.tile_assign(g, g1 * s1)  # g's last reader, the matmul above, is done
        gb1 += wp.tile_sum(g1, axis=0)
        wp.tile_matmul(wp.tile_transpose(g), a0, gw1, alpha=u1)
        if want_dx != 0:
            wp.tile_matmul(g, k1, d0, alpha=u1, beta=0.0)
            wp.tile_store(dx, wp.tile_astype(d0, dx.dtype), offset=(row, 0))
    wp.tile_store(dw1, wp.tile_reshape(gw1, shape=(1, HIDDEN_MAX, IN_MAX)), offset=(blk, 0, 0))
    wp.tile_store(dw2, wp.tile_reshape(gw2, shape=(1, HIDDEN_MAX, HIDDEN_MAX)), offset=(blk, 0, 0))
    wp.tile_store(dw3, wp.tile_reshape(gw3, shape=(1, OUT_MAX, HIDDEN_MAX)), offset=(blk, 0, 0))
    wp.tile_store(db1, wp.tile_reshape(gb1, shape=(1, HIDDEN_MAX)), offset=(blk, 0))
    wp.tile_store(db2, wp.tile_reshape(gb2, shape=(1, HIDDEN_MAX)), offset=(blk, 0))
    wp.tile_store(db3, wp.tile_reshape(gb3, shape=(1, OUT_MAX)), offset=(blk, 0))


KERNELS = (mlp2_forward, mlp3_forward, mlp2_backward, mlp3_backward)


def declare_overloads(acc, lo) -> None:
    """Declare all four kernels' overloads for arrays of dtype `acc` and compute dtype `lo` (call before
    the first launch of that pair): the module then builds once for them, not once more for each kernel
    overload a launch adds (every rebuild compiles all the module's overloads again; on CUDA each matmul
    is a cuBLASDx build, seconds each)."""
    for kernel in KERNELS:
        wp.overload(kernel, {a.label: lo if a.label == "lo" else wp.array(dtype=acc, ndim=a.type.ndim)
                             for a in kernel.adj.args if a.label not in ("n_blocks", "rescale", "want_dx")})
