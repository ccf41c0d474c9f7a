"""NeuS opacity, transmittance and compositing (paper eq. 1-2), as pure functions.

Axis conventions: samples lie along the LAST axis. `sdf` float32 [..., S] at sorted samples
t [..., S]; `alpha` and `weights` float32 [..., S] aligned with them; per-sample values
float32 [..., S, C]. The opacity of sample i uses samples i and i + 1, so the last sample's
alpha is 0: a surface between t_i and t_i+1 puts its weight on sample i.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

LOGIT_CLAMP = 1e6  # |xi * s| beyond this changes no alpha in float32; keeps inf/nan out
LOG_XI_MAX = 30.0  # xi = exp(10 s0) is clamped to exp(30) ~ 1e13


def inv_s(s0: jax.Array) -> jax.Array:
    """The NeuS temperature xi = exp(10 s0) (paper: Phi(s) = sigmoid(xi s)), clamped."""
    return jnp.exp(jnp.clip(10.0 * s0, -LOG_XI_MAX, LOG_XI_MAX))


def neus_alpha(sdf: jax.Array, xi: jax.Array) -> jax.Array:
    """alpha_i = max((Phi(s_i) - Phi(s_i+1)) / Phi(s_i), 0), Phi = sigmoid(xi s); [..., S].

    Written as max(-expm1(log Phi(s_i+1) - log Phi(s_i)), 0) with log-sigmoids, so it and its
    gradients stay finite for any finite sdf (0 .. 1e30, either sign) and temperature.
    `xi` is a scalar or float32 [..., 1] (one temperature per ray).
    """
    x = jnp.clip(xi * sdf, -LOGIT_CLAMP, LOGIT_CLAMP)
    log_phi = jax.nn.log_sigmoid(x)
    delta = log_phi[..., 1:] - log_phi[..., :-1]  # log(Phi(s_i+1) / Phi(s_i))
    alpha = jnp.maximum(-jnp.expm1(jnp.minimum(delta, 0.0)), 0.0)
    return jnp.concatenate([alpha, jnp.zeros_like(alpha[..., :1])], axis=-1)


def transmittance(alpha: jax.Array) -> jax.Array:
    """T_i = prod_{m < i} (1 - alpha_m), float32 [..., S] (T_0 = 1)."""
    keep = jnp.cumprod(1.0 - alpha, axis=-1)
    return jnp.concatenate([jnp.ones_like(alpha[..., :1]), keep[..., :-1]], axis=-1)


def weights_from_alpha(alpha: jax.Array) -> jax.Array:
    """w_i = T_i alpha_i, float32 [..., S]; non-negative, summing to at most 1."""
    return transmittance(alpha) * alpha


def composite(weights: jax.Array, values: jax.Array) -> jax.Array:
    """sum_i w_i f(p_i): weights [..., S], values [..., S, C] -> [..., C] (paper eq. 1).

    Broadcast-multiply and sum over S: on CPU 1.5-3x faster than the einsum's batched
    matvec for C = 12-64 (class, instance and feature channels), the same for C = 3.
    """
    return jnp.sum(weights[..., None] * values, axis=-2)


def composite_scalar(weights: jax.Array, values: jax.Array) -> jax.Array:
    """sum_i w_i f_i for scalar per-sample values: weights, values [..., S] -> [...]."""
    return jnp.sum(weights * values, axis=-1)


def interval_midpoints(t: jax.Array) -> jax.Array:
    """float32 [..., S] centres of [t_i, t_i+1] (the last sample keeps its t; its alpha is 0).

    Depth is composited at these: the surface that gives sample i its weight lies between
    t_i and t_i+1, so the midpoint removes the half-spacing bias of compositing t_i.
    """
    mid = 0.5 * (t[..., 1:] + t[..., :-1])
    return jnp.concatenate([mid, t[..., -1:]], axis=-1)
