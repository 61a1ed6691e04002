"""Adam (Kingma & Ba 2015) on flat float32 parameter arrays, with the step counter on the device.

Keeping the counter in a device array (instead of a launch argument) lets a whole optimisation iteration
be captured once as a CUDA graph and replayed.
"""

import warp as wp


@wp.kernel
def adam_step_kernel(
    grad: wp.array(dtype=float),
    step: wp.array(dtype=int),
    lr: float,
    beta1: float,
    beta2: float,
    eps: float,
    m: wp.array(dtype=float),
    v: wp.array(dtype=float),
    params: wp.array(dtype=float),
):
    """params -= lr · m̂ / (sqrt(v̂) + eps), with m̂, v̂ the bias-corrected moments after step[0] + 1 steps."""
    i = wp.tid()
    g = grad[i]
    m_new = beta1 * m[i] + (1.0 - beta1) * g
    v_new = beta2 * v[i] + (1.0 - beta2) * g * g
    m[i] = m_new
    v[i] = v_new
    t = float(step[0] + 1)
    m_hat = m_new / (1.0 - wp.pow(beta1, t))
    v_hat = v_new / (1.0 - wp.pow(beta2, t))
    params[i] = params[i] - lr * m_hat / (wp.sqrt(v_hat) + eps)


@wp.kernel
def increment_counter_kernel(counter: wp.array(dtype=int)):
    """counter[0] += 1 (launched with dim 1)."""
    counter[0] = counter[0] + 1
