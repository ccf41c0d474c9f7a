"""The paper's losses as pure functions with keyword-only arguments and validity masks.

Every loss is a mean over the entries its mask marks valid (0 when none are): masks are
float32 or bool, shaped like the per-entry loss. Units: the SDF loss compares SDF and the
along-ray distance b in METRES (the field's normalised SDF times SceneNorm.scale), so
`tau`, `beta` and the band are the metric values of the config (sdf_tau_m, sdf_beta in
1/m). The eikonal term is in normalised units, where |grad s_n| = 1 for a true SDF.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

PROB_FLOOR = 1e-6  # log of a composited probability is floored here (empty rays)


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of x over mask (same shape), 0 when empty; masked-out entries may be NaN."""
    m = mask.astype(bool)
    return jnp.sum(jnp.where(m, x, 0.0)) / jnp.maximum(jnp.sum(m.astype(x.dtype)), 1.0)


def sdf_loss_terms(*, sdf: jax.Array, b: jax.Array, tau: float,
                   beta: float) -> tuple[jax.Array, jax.Array]:
    """Per-sample truncated SDF loss and its near-surface mask (paper eq. L_SDF).

    sdf, b: float32 [...] metres; b = D(x) - rho is the along-ray distance from the sample to
    the observed surface. |b| <= tau: |s - b|; otherwise max(0, exp(-beta s) - 1, s - b).
    """
    near = jnp.abs(b) <= tau
    free = jnp.maximum(jnp.maximum(_expm1_linear_tail(-beta * sdf), 0.0), sdf - b)
    return jnp.where(near, jnp.abs(sdf - b), free), near


EXP_TAIL = 10.0  # -beta s beyond which exp(-beta s) - 1 continues as its tangent line


def _expm1_linear_tail(x: jax.Array) -> jax.Array:
    """expm1(x) for x <= 10, then its tangent: finite, and never a zero gradient.

    A clamp of x would zero the gradient exactly where free space is most wrong: an
    outdoor scene normalised by ~50 m starts with SDFs of tens of metres below zero, and
    the far term then pushed on nothing (the street's stage 1 never formed a surface).
    """
    return jnp.expm1(jnp.minimum(x, EXP_TAIL)) + np.exp(EXP_TAIL) * jnp.maximum(x - EXP_TAIL, 0.0)


def sdf_loss(*, sdf: jax.Array, b: jax.Array, mask: jax.Array, tau: float,
             beta: float) -> tuple[jax.Array, jax.Array]:
    """(near, far) means of the truncated SDF loss over valid samples [...] in each region."""
    per, near = sdf_loss_terms(sdf=sdf, b=b, tau=tau, beta=beta)
    mask = mask.astype(bool)
    return masked_mean(per, mask & near), masked_mean(per, mask & ~near)


def distortion(*, weights: jax.Array, mid: jax.Array, width: jax.Array,
               mask: jax.Array) -> jax.Array:
    """mip-NeRF 360's distortion loss: a ray's weight spread along it (a floater in front of
    its surface) costs the pairwise distance of the spread (ours, an outdoor option).

    weights [R, S] rendering weights; mid, width [R, S] metres: each weight's interval centre
    (sorted along the ray) and length; mask [R]. Mean over the masked rays, metres. The
    pairwise sum is taken in O(S) with running sums (mid sorted: |m_i - m_j| = m_i - m_j
    for j < i) instead of an [R, S, S] array.
    """
    w_before = jnp.cumsum(weights, axis=-1) - weights  # sum_{j<i} w_j
    wm_before = jnp.cumsum(weights * mid, axis=-1) - weights * mid  # sum_{j<i} w_j m_j
    pair = 2.0 * jnp.sum(weights * (mid * w_before - wm_before), axis=-1)
    return masked_mean(pair + jnp.sum(weights * weights * width, axis=-1) / 3.0, mask)


def safe_norm(v: jax.Array) -> jax.Array:
    """|v| over the last axis with a finite gradient at v = 0 (double-where, optax safe_norm)."""
    sq = jnp.sum(v * v, axis=-1)
    nz = sq > 1e-20
    return jnp.where(nz, jnp.sqrt(jnp.where(nz, sq, 1.0)), 0.0)


def eikonal(*, grad: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean (1 - |grad s|)^2 of grad float32 [..., 3] over mask [...]."""
    return masked_mean((1.0 - safe_norm(grad)) ** 2, mask)


def depth_l1(*, pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean |D(x) - u_d(x)| over rays with depth; pred, target float32 [R] metres."""
    return masked_mean(jnp.abs(pred - target), mask)


def color_l2(*, pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean ||I(x) - u_c(x)||^2 over rays; pred, target float32 [R, 3] in [0, 1]."""
    return masked_mean(jnp.sum((pred - target) ** 2, axis=-1), mask)


def cross_entropy(*, probs: jax.Array, labels: jax.Array, mask: jax.Array,
                  class_weight: jax.Array | None = None) -> jax.Array:
    """Mean -log u_l(x)[label] of composited probabilities probs [R, K], labels int [R].

    The composited distribution sums to the ray's opacity (<= 1), as in the paper, so the
    loss also asks label-carrying rays to be opaque in the (detached) label weights.
    class_weight: float32 [K], each ray's term times its label's weight (None: all 1).
    """
    labels = labels.astype(jnp.int32)
    p = jnp.take_along_axis(probs, labels[:, None], axis=-1)[:, 0]
    nll = -jnp.log(jnp.maximum(p, PROB_FLOOR))
    if class_weight is not None:
        nll = nll * class_weight[labels]
    return masked_mean(nll, mask)


def class_weights(counts: np.ndarray, *, power: float, max_weight: float) -> np.ndarray:
    """Per-class weights float32 [C + 1] of the semantic loss from label pixel counts [C + 1].

    Median-frequency balancing raised to `power` (0: every class 1, the paper; 1: Eigen &
    Fergus), so a class labelled on few pixels (a street's poles) is not outvoted where a
    big neighbour's masks spill onto it: w_c = (median f / f_c) ** power over the labelled
    classes (f_c their shares of the labelled pixels, id 0 = unknown excluded), clipped to
    [1 / max_weight, max_weight], then scaled so the pixel-weighted mean is 1 (the loss keeps
    its scale). Unknown (0) and classes without pixels get 0.
    """
    counts = np.asarray(counts, np.float64).reshape(-1)
    if power < 0 or max_weight < 1:
        raise ValueError(f"class_weights: expected power >= 0 and max_weight >= 1, got "
                         f"{power!r} and {max_weight!r}")
    out = np.zeros(counts.shape, np.float64)
    present = counts > 0
    present[0] = False
    if not present.any():
        return out.astype(np.float32)
    share = counts[present] / counts[present].sum()
    w = np.clip((np.median(share) / share) ** float(power), 1.0 / max_weight, max_weight)
    out[present] = w / np.sum(share * w)
    return out.astype(np.float32)


def feature_l2(*, pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean ||V_64(x) - u_v(x)||^2 over rays; pred, target float32 [R, D]."""
    return masked_mean(jnp.sum((pred - target) ** 2, axis=-1), mask)


def contrastive_mask_loss(*, embedding: jax.Array, mask_id: jax.Array, frame: jax.Array,
                          mask: jax.Array, temperature: float) -> jax.Array:
    """Supervised-contrastive loss (Khosla et al. 2020) pulling rays of one mask together and
    pushing the masks of one frame apart (Contrastive Lift / PVLFF instance embeddings).

    embedding float32 [R, D] (compared as unit vectors); mask_id int [R], unique over frames
    (e.g. frame * 65536 + per-frame id); frame int [R]; mask [R] marks rays on a mask. Pairs
    are formed only within a frame (ids of different frames are unrelated). Per anchor with
    at least one positive: -mean over positives p of log softmax_a(e.e_a / temperature)[p]
    over the other valid rays a of its frame. Mean over those anchors (0 if none).
    """
    e = embedding / jnp.maximum(safe_norm(embedding), 1e-6)[:, None]
    sim = (e @ e.T) / temperature  # [R, R]
    m = mask.astype(bool)
    pair = m[:, None] & m[None, :] & (frame[:, None] == frame[None, :]) \
        & ~jnp.eye(m.shape[0], dtype=bool)
    pos = pair & (mask_id[:, None] == mask_id[None, :])
    log_denom = jax.nn.logsumexp(jnp.where(pair, sim, -1e9), axis=1)  # finite: no NaN grads
    n_pos = jnp.sum(pos, axis=1)
    per = -jnp.sum(jnp.where(pos, sim - log_denom[:, None], 0.0), axis=1) \
        / jnp.maximum(n_pos, 1)
    return masked_mean(per, m & (n_pos > 0))
