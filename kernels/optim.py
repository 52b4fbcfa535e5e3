"""Masked Adam for the latent grid (DVGO's masked Adam): one thread per element, and only elements whose
gradient is nonzero move. A training batch touches the trilinear corners of its samples, a small share of
a 256^3 grid: dense Adam reads and writes every element's parameter and both moments each step (~7.5 GB
for 256^3 x 16 in float32), this kernel reads the gradient and updates only the touched elements.

The update is torch.optim.Adam's (no weight decay, no amsgrad), with the step count t shared by all
elements (bias corrections 1 - beta^t): param -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps).
An untouched element keeps its moments as they were (they do not decay), as in DVGO. The whole update is
skipped when found_inf[0] > 0 (the trainer's non-finite guard).
"""
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def masked_adam(
    param: wp.array(dtype=wp.float32),
    grad: wp.array(dtype=wp.float32),
    exp_avg: wp.array(dtype=wp.float32),
    exp_avg_sq: wp.array(dtype=wp.float32),
    lr: wp.array(dtype=wp.float32),
    step: wp.array(dtype=wp.float32),
    found_inf: wp.array(dtype=wp.float32),
    beta1: float,
    beta2: float,
    eps: float,
):
    i = wp.tid()
    g = grad[i]
    if g == 0.0 or found_inf[0] > 0.0:
        return
    m = beta1 * exp_avg[i] + (1.0 - beta1) * g
    v = beta2 * exp_avg_sq[i] + (1.0 - beta2) * g * g
    exp_avg[i] = m
    exp_avg_sq[i] = v
    t = step[0]
    bias1 = 1.0 - wp.pow(beta1, t)
    bias2 = 1.0 - wp.pow(beta2, t)
    param[i] = param[i] - (lr[0] / bias1) * m / (wp.sqrt(v) / wp.sqrt(bias2) + eps)
