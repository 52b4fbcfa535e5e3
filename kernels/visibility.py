"""Visibility and termination depth by marching a dense density grid (one thread per (x, w) pair).

For a point x and a unit direction w the kernel marches the segment [near, far] of the ray x + t w,
where [near, far] is the part inside the box (near clamped to >= 0) cut at t_max, at a fixed step
(samples [near + i step, min(near + (i+1) step, far)], the rule of `reference.uniform_samples`) and
returns

    V = exp(-sum_i tau_i)                          (transmittance to the box exit)
    D = sum_i T_i (1 - exp(-tau_i)) t_mid_i        (expected termination depth, NOT normalised by 1 - V)

with tau_i = sigma(t_mid_i) * (t1_i - t0_i) sanitised like kernels/composite.py. D is the discrete
form of int T(t) sigma(t) t dt, the convention of `composite`'s depth; the depth of the hit point,
given that the ray hits, is D / (1 - V).

The density is a vertex grid [X, Y, Z] over the box (voxel coordinate (p - lo) / (hi - lo) * (res - 1),
trilinear, clamped: the lookup of kernels/trilinear.py). An optional occupancy grid [Ox, Oy, Oz] of
cells over the same box (uint8, 0 = empty) makes the march skip every sample whose midpoint lies in an
empty cell, jumping straight past the cell; such samples count as tau = 0. The march stops after the
first sample that leaves the transmittance below eps (eps = 0: never). Both rules are mirrored exactly
by the PyTorch twin `gridnerf.twins.visibility_march_torch`.

params = [lo_x, lo_y, lo_z, hi_x, hi_y, hi_z, step, eps] in the dtype of the points.

`head_inputs` (below) builds the VisibilityHead's MLP input and box-exit distance in one pass; its twin is
`gridnerf.twins.head_inputs_torch`.
"""
from typing import Any

import warp as wp

from .composite import kahan_add, one_minus_exp_neg, sanitized_tau
from .trilinear import cell_and_fraction, clamped_corner, corner_index, corner_weight


@wp.func
def _density_at(density: wp.array3d(dtype=Any), cx: Any, cy: Any, cz: Any):
    rx = density.shape[0]
    ry = density.shape[1]
    rz = density.shape[2]
    bx, fx = cell_and_fraction(cx, rx)
    by, fy = cell_and_fraction(cy, ry)
    bz, fz = cell_and_fraction(cz, rz)
    acc = type(fx)(0.0)
    for corner in range(8):
        acc += corner_weight(corner, fx, fy, fz) * density[
            clamped_corner(bx, corner >> 2, rx), clamped_corner(by, (corner >> 1) & 1, ry), clamped_corner(bz, corner & 1, rz)]
    return acc


@wp.func
def _slab(o: Any, d: Any, lo: Any, hi: Any):
    """Entry and exit of the ray o + t d across [lo, hi] on one axis (a zero d gives +-huge)."""
    tiny = type(d)(1.0e-30)
    safe = d
    if wp.abs(d) < tiny:
        safe = wp.where(d < type(d)(0.0), -tiny, tiny)
    inv = type(d)(1.0) / safe
    t0 = (lo - o) * inv
    t1 = (hi - o) * inv
    return wp.min(t0, t1), wp.max(t0, t1)


@wp.func
def _cell_exit(p: Any, d: Any, lo: Any, size: Any):
    """Distance along d from p to the exit of the cell [lo, lo + size] on one axis (huge if d = 0)."""
    zero = type(d)(0.0)
    if d > zero:
        return (lo + size - p) / d
    if d < zero:
        return (lo - p) / d
    return type(d)(1.0e30)


@wp.func
def _cell_index(p: Any, lo: Any, hi: Any, res: int):
    c = (p - lo) / (hi - lo) * type(p)(float(res))
    return wp.min(wp.max(int(wp.floor(c)), 0), res - 1)


@wp.kernel
def visibility_march(
    density: wp.array3d(dtype=Any),
    occupancy: wp.array3d(dtype=wp.uint8),
    use_occupancy: int,
    params: wp.array(dtype=Any),
    origins: wp.array2d(dtype=Any),
    dirs: wp.array2d(dtype=Any),
    t_max: wp.array(dtype=Any),
    out_vis: wp.array(dtype=Any),
    out_depth: wp.array(dtype=Any),
    out_samples: wp.array(dtype=wp.int32),
):
    r = wp.tid()
    zero = params.dtype(0.0)
    half = params.dtype(0.5)
    lo_x = params[0]
    lo_y = params[1]
    lo_z = params[2]
    hi_x = params[3]
    hi_y = params[4]
    hi_z = params[5]
    step = params[6]
    eps = params[7]
    ox = origins[r, 0]
    oy = origins[r, 1]
    oz = origins[r, 2]
    dx = dirs[r, 0]
    dy = dirs[r, 1]
    dz = dirs[r, 2]
    ax0, ax1 = _slab(ox, dx, lo_x, hi_x)
    ay0, ay1 = _slab(oy, dy, lo_y, hi_y)
    az0, az1 = _slab(oz, dz, lo_z, hi_z)
    near = wp.max(wp.max(wp.max(ax0, ay0), az0), zero)
    far = wp.min(wp.min(wp.min(ax1, ay1), az1), t_max[r])
    far = wp.max(far, near)
    rx = density.shape[0]
    ry = density.shape[1]
    rz = density.shape[2]
    gx = params.dtype(float(rx - 1)) / (hi_x - lo_x)
    gy = params.dtype(float(ry - 1)) / (hi_y - lo_y)
    gz = params.dtype(float(rz - 1)) / (hi_z - lo_z)
    qx = occupancy.shape[0]
    qy = occupancy.shape[1]
    qz = occupancy.shape[2]
    n_steps = int(wp.ceil((far - near) / step))
    tau_acc = zero
    tau_err = zero
    dep = zero
    count = int(0)
    i = int(0)
    while i < n_steps:
        t0 = near + params.dtype(float(i)) * step
        t1 = wp.min(t0 + step, far)
        tm = half * (t0 + t1)
        px = ox + tm * dx
        py = oy + tm * dy
        pz = oz + tm * dz
        if use_occupancy != 0:
            cx = _cell_index(px, lo_x, hi_x, qx)
            cy = _cell_index(py, lo_y, hi_y, qy)
            cz = _cell_index(pz, lo_z, hi_z, qz)
            if occupancy[cx, cy, cz] == wp.uint8(0):
                sx = (hi_x - lo_x) / params.dtype(float(qx))
                sy = (hi_y - lo_y) / params.dtype(float(qy))
                sz = (hi_z - lo_z) / params.dtype(float(qz))
                ex = _cell_exit(px, dx, lo_x + params.dtype(float(cx)) * sx, sx)
                ey = _cell_exit(py, dy, lo_y + params.dtype(float(cy)) * sy, sy)
                ez = _cell_exit(pz, dz, lo_z + params.dtype(float(cz)) * sz, sz)
                t_exit = tm + wp.min(wp.min(ex, ey), ez)
                # First sample whose midpoint near + (j + 1/2) step lies at or past the cell's exit:
                # every sample in between has its midpoint inside this empty cell.
                j = int(wp.ceil((t_exit - near) / step - half))
                i = wp.max(i + 1, j)
                continue
        sigma = _density_at(density, (px - lo_x) * gx, (py - lo_y) * gy, (pz - lo_z) * gz)
        tau, _pass = sanitized_tau(sigma, t0, t1)
        w = wp.exp(-tau_acc) * one_minus_exp_neg(tau)
        dep += w * tm
        tau_acc, tau_err = kahan_add(tau_acc, tau_err, tau)
        count += 1
        i += 1
        if wp.exp(-tau_acc) < eps:
            break
    out_vis[r] = wp.exp(-tau_acc)
    out_depth[r] = dep
    out_samples[r] = count


# ----------------------------------------------------------------------------------------- head inputs

@wp.func
def _slab_span(o: Any, d: Any, lo: Any, hi: Any):
    """(tmin, tmax) of the ray o + t d across [lo, hi] on one axis by the rules of ray_aabb_intersect: a
    zero d keeps the slab whole when lo <= o <= hi (faces included), else empty."""
    inf = type(d)(wp.inf)
    if d == type(d)(0.0):
        if o >= lo and o <= hi:
            return -inf, inf
        return inf, -inf
    t0 = (lo - o) / d
    t1 = (hi - o) / d
    return wp.min(t0, t1), wp.max(t0, t1)


@wp.func
def _box_exit(box: wp.array2d(dtype=Any), x: wp.array2d(dtype=Any), w: wp.array2d(dtype=Any), i: int):
    """t_exit of ray_aabb_intersect(x[i], w[i], box): 0 for misses, non-finite near, NaN and w = 0."""
    zero = x.dtype(0.0)
    near = zero
    far = x.dtype(wp.inf)
    bad = int(0)  # torch's min / max propagate NaN, wp.min / wp.max do not: track it
    flat = int(0)
    for a in range(3):
        t0, t1 = _slab_span(x[i, a], w[i, a], box[0, a], box[1, a])
        if wp.isnan(t0) or wp.isnan(t1):
            bad = 1
        if w[i, a] == zero:
            flat += 1
        near = wp.max(near, t0)
        far = wp.min(far, t1)
    if bad != 0 or flat == 3 or not (far >= near) or not wp.isfinite(near):
        return zero
    return far


@wp.func
def _log1p(v: Any):
    """log(1 + v) without the cancellation of log(1 + v) for small v (Goldberg's rule)."""
    one = type(v)(1.0)
    u = one + v
    if u == one or wp.isinf(u):
        return v
    return wp.log(u) * (v / (u - one))


@wp.func
def _fourier(out: wp.array2d(dtype=Any), i: int, col: int, v: Any, n: int):
    """Write fourier_encode(v, n) of a 3-vector at out[i, col:]: v, sin(2^k pi v_c) at c n + k, cos (same
    order); returns the next column."""
    for c in range(3):
        out[i, col + c] = v[c]
    two = out.dtype(2.0)
    for c in range(3):
        freq = out.dtype(wp.pi)  # 2^k pi rounded as torch rounds it: pi in the dtype, times 2^k (exact)
        for k in range(n):
            ang = v[c] * freq
            out[i, col + 3 + c * n + k] = wp.sin(ang)
            out[i, col + 3 + 3 * n + c * n + k] = wp.cos(ang)
            freq = freq * two
    return col + 3 + 6 * n


@wp.kernel(enable_backward=False)
def head_inputs(
    grid: wp.array2d(dtype=Any),
    res_x: int,
    res_y: int,
    res_z: int,
    box: wp.array2d(dtype=Any),
    probe: wp.array3d(dtype=Any),
    probe_voxel: wp.array(dtype=Any),
    probe_step: wp.array(dtype=Any),
    x: wp.array2d(dtype=Any),
    w: wp.array2d(dtype=Any),
    dir_freqs: int,
    pos_freqs: int,
    probe_samples: int,
    out: wp.array2d(dtype=Any),
    coords: wp.array2d(dtype=Any),
    t_exit: wp.array(dtype=Any),
):
    """The VisibilityHead's MLP input for one query (x[i], w[i]), one thread each (dim N):
    out[i] = [feats (F) | fourier(w, dir_freqs) | fourier(2 unit - 1, pos_freqs) | probe (K)], with
    unit = (x - lo) / (hi - lo), feats the trilinear lookup of the latent grid [X*Y*Z, F] at
    coords[i] = unit * (res - 1) (written for the backward), probe k = log(1 + max(sigma, 0) h) of the
    probe density [X, Y, Z] at clamp(x + k h w, lo, hi) (voxel coordinate (p - lo) / probe_voxel),
    k = 1..K, h = probe_step[0]; and t_exit[i], the distance from x to the exit of the box [2, 3]."""
    i = wp.tid()
    zero = x.dtype(0.0)
    one = x.dtype(1.0)
    two = x.dtype(2.0)
    ux = (x[i, 0] - box[0, 0]) / (box[1, 0] - box[0, 0])
    uy = (x[i, 1] - box[0, 1]) / (box[1, 1] - box[0, 1])
    uz = (x[i, 2] - box[0, 2]) / (box[1, 2] - box[0, 2])
    cx = ux * x.dtype(float(res_x - 1))
    cy = uy * x.dtype(float(res_y - 1))
    cz = uz * x.dtype(float(res_z - 1))
    coords[i, 0] = cx
    coords[i, 1] = cy
    coords[i, 2] = cz
    bx, fx = cell_and_fraction(cx, res_x)
    by, fy = cell_and_fraction(cy, res_y)
    bz, fz = cell_and_fraction(cz, res_z)
    n_feat = grid.shape[1]
    for f in range(n_feat):
        acc = zero
        for corner in range(8):  # the order of trilinear_forward
            v = corner_index(corner, bx, by, bz, res_x, res_y, res_z)
            acc += corner_weight(corner, fx, fy, fz) * grid[v, f]
        out[i, f] = acc
    col = _fourier(out, i, n_feat, wp.vector(w[i, 0], w[i, 1], w[i, 2]), dir_freqs)
    col = _fourier(out, i, col, wp.vector(two * ux - one, two * uy - one, two * uz - one), pos_freqs)
    h = probe_step[0]
    for k in range(probe_samples):
        hk = h * x.dtype(float(k + 1))
        px = wp.min(wp.max(x[i, 0] + hk * w[i, 0], box[0, 0]), box[1, 0])
        py = wp.min(wp.max(x[i, 1] + hk * w[i, 1], box[0, 1]), box[1, 1])
        pz = wp.min(wp.max(x[i, 2] + hk * w[i, 2], box[0, 2]), box[1, 2])
        sigma = _density_at(probe, (px - box[0, 0]) / probe_voxel[0], (py - box[0, 1]) / probe_voxel[1],
                            (pz - box[0, 2]) / probe_voxel[2])
        out[i, col + k] = _log1p(wp.max(sigma, zero) * h)
    t_exit[i] = _box_exit(box, x, w, i)
