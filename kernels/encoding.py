"""Real spherical harmonics of view directions, up to degree 3 (one thread per direction, forward only:
directions carry no gradient in the field). Twin: gridnerf.encoding.sh_encode_torch (same constants)."""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def sh_encode(d: wp.array2d(dtype=Any), degree: int, out: wp.array2d(dtype=Any)):
    """d [N, 3] unit directions -> out [N, (degree + 1)^2]."""
    i = wp.tid()
    x = d[i, 0]
    y = d[i, 1]
    z = d[i, 2]
    out[i, 0] = type(x)(0.28209479177387814)
    if degree >= 1:
        out[i, 1] = type(x)(-0.4886025119029199) * y
        out[i, 2] = type(x)(0.4886025119029199) * z
        out[i, 3] = type(x)(-0.4886025119029199) * x
    if degree >= 2:
        xx = x * x
        yy = y * y
        zz = z * z
        out[i, 4] = type(x)(1.0925484305920792) * x * y
        out[i, 5] = type(x)(-1.0925484305920792) * y * z
        out[i, 6] = type(x)(0.31539156525252005) * (type(x)(2.0) * zz - xx - yy)
        out[i, 7] = type(x)(-1.0925484305920792) * x * z
        out[i, 8] = type(x)(0.5462742152960396) * (xx - yy)
        if degree >= 3:
            out[i, 9] = type(x)(-0.5900435899266435) * y * (type(x)(3.0) * xx - yy)
            out[i, 10] = type(x)(2.890611442640554) * x * y * z
            out[i, 11] = type(x)(-0.4570457994644658) * y * (type(x)(4.0) * zz - xx - yy)
            out[i, 12] = type(x)(0.3731763325901154) * z * (type(x)(2.0) * zz - type(x)(3.0) * xx - type(x)(3.0) * yy)
            out[i, 13] = type(x)(-0.4570457994644658) * x * (type(x)(4.0) * zz - xx - yy)
            out[i, 14] = type(x)(1.445305721320277) * z * (xx - yy)
            out[i, 15] = type(x)(-0.5900435899266435) * x * (xx - type(x)(3.0) * yy)
