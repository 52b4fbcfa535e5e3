"""Volume rendering of packed samples (one thread per ray), forward and backward.

Samples of a ray are contiguous: ray r owns samples offsets[r] .. offsets[r+1]-1. Optical depth
tau = sigma * (t_end - t_start) is sanitised by one rule shared with the PyTorch twin: NaN or negative
tau counts as 0 and tau above TAU_MAX is clamped to TAU_MAX, with zero gradient outside [0, TAU_MAX].
Transmittance is exp(-accumulated tau) (a compensated sum), so it can never go negative or above 1.
"""
from typing import Any

import warp as wp

# Gradients are hand-written below: skipping Warp's adjoint code halves compile time.
wp.set_module_options({"enable_backward": False})

TAU_MAX = 1.0e3  # exp(-1e3) is 0 in float64 as in float32: more optical depth changes nothing.


@wp.func
def one_minus_exp_neg(x: Any):
    """1 - exp(-x) without cancellation for small x (Kahan's expm1 trick; Warp has no expm1)."""
    u = wp.exp(-x)
    one = type(x)(1.0)
    if u == one:
        return x
    um1 = u - one
    if um1 == -one:
        return one
    return -um1 * (-x) / wp.log(u)


@wp.func
def kahan_add(total: Any, err: Any, x: Any):
    """Compensated sum: optical depth over 10^5 samples keeps float32 accuracy."""
    y = x - err
    t = total + y
    return t, (t - total) - y


@wp.func
def sanitized_tau(sigma: Any, t0: Any, t1: Any):
    """Return (tau, 1 if the gradient passes else 0)."""
    tau = sigma * (t1 - t0)
    limit = type(tau)(TAU_MAX)
    zero = type(tau)(0.0)
    if tau >= zero and tau <= limit:
        return tau, type(tau)(1.0)
    if tau > limit:
        return limit, zero
    return zero, zero


@wp.kernel
def composite_forward(
    sigma: wp.array(dtype=Any),
    rgb: wp.array2d(dtype=Any),
    t_start: wp.array(dtype=Any),
    t_end: wp.array(dtype=Any),
    offsets: wp.array(dtype=wp.int32),
    out_rgb: wp.array2d(dtype=Any),
    out_opacity: wp.array(dtype=Any),
    out_depth: wp.array(dtype=Any),
):
    r = wp.tid()
    zero = out_opacity.dtype(0.0)
    half = out_opacity.dtype(0.5)
    tau_acc = zero
    tau_err = zero
    cr = zero
    cg = zero
    cb = zero
    dep = zero
    for s in range(offsets[r], offsets[r + 1]):
        tau, _pass = sanitized_tau(sigma[s], t_start[s], t_end[s])
        w = wp.exp(-tau_acc) * one_minus_exp_neg(tau)
        cr += w * rgb[s, 0]
        cg += w * rgb[s, 1]
        cb += w * rgb[s, 2]
        dep += w * half * (t_start[s] + t_end[s])
        tau_acc, tau_err = kahan_add(tau_acc, tau_err, tau)
    out_rgb[r, 0] = cr
    out_rgb[r, 1] = cg
    out_rgb[r, 2] = cb
    # 1 - T_final rather than the sum of weights: exact to rounding for long rays and never above 1.
    out_opacity[r] = one_minus_exp_neg(tau_acc)
    out_depth[r] = dep


@wp.kernel
def composite_backward(
    sigma: wp.array(dtype=Any),
    rgb: wp.array2d(dtype=Any),
    t_start: wp.array(dtype=Any),
    t_end: wp.array(dtype=Any),
    offsets: wp.array(dtype=wp.int32),
    grad_out_rgb: wp.array2d(dtype=Any),
    grad_opacity: wp.array(dtype=Any),
    grad_depth: wp.array(dtype=Any),
    grad_sigma: wp.array(dtype=Any),
    grad_rgb: wp.array2d(dtype=Any),
):
    """dL/dsigma_i = delta_i * (T_{i+1} g_i - sum_{k>i} w_k g_k), g_k = dL/dw_k; dL/drgb_i = w_i dL/dC."""
    r = wp.tid()
    zero = grad_opacity.dtype(0.0)
    half = grad_opacity.dtype(0.5)
    gr = grad_out_rgb[r, 0]
    gg = grad_out_rgb[r, 1]
    gb = grad_out_rgb[r, 2]
    ga = grad_opacity[r]
    gd = grad_depth[r]
    # Pass 1: total of w_k g_k over the ray.
    total = zero
    tau_acc = zero
    tau_err = zero
    for s in range(offsets[r], offsets[r + 1]):
        tau, _pass = sanitized_tau(sigma[s], t_start[s], t_end[s])
        w = wp.exp(-tau_acc) * one_minus_exp_neg(tau)
        g = gr * rgb[s, 0] + gg * rgb[s, 1] + gb * rgb[s, 2] + ga + gd * half * (t_start[s] + t_end[s])
        total += w * g
        tau_acc, tau_err = kahan_add(tau_acc, tau_err, tau)
    # Pass 2: the suffix sum is the total less the running prefix.
    prefix = zero
    tau_acc = zero
    tau_err = zero
    for s in range(offsets[r], offsets[r + 1]):
        tau, passes = sanitized_tau(sigma[s], t_start[s], t_end[s])
        trans = wp.exp(-tau_acc)
        w = trans * one_minus_exp_neg(tau)
        g = gr * rgb[s, 0] + gg * rgb[s, 1] + gb * rgb[s, 2] + ga + gd * half * (t_start[s] + t_end[s])
        prefix += w * g
        tau_acc, tau_err = kahan_add(tau_acc, tau_err, tau)
        trans_next = wp.exp(-tau_acc)
        grad_sigma[s] = passes * (t_end[s] - t_start[s]) * (trans_next * g - (total - prefix))
        grad_rgb[s, 0] = w * gr
        grad_rgb[s, 1] = w * gg
        grad_rgb[s, 2] = w * gb
