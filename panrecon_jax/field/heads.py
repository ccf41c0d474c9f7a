"""The small MLP heads of the field (plain pytrees of arrays) and the view-direction encoding.

An MLP is a list of layers {'w': float32 [in, out], 'b': float32 [out]}; `mlp_apply` runs it
on float32 [M, in] with an activation between layers and none after the last. All heads are
plain functions over these pytrees (no Flax modules), so params are a nested dict that optax
and flax.serialization handle directly.
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

Params = list  # [{'w': [in, out], 'b': [out]}, ...]


def mlp_init(key: jax.Array, dims: tuple[int, ...]) -> Params:
    """He-uniform weights, zero biases, for layer sizes dims = (in, hidden..., out)."""
    keys = jax.random.split(key, len(dims) - 1)
    layers = []
    for k, d_in, d_out in zip(keys, dims[:-1], dims[1:]):
        bound = math.sqrt(6.0 / d_in)
        layers.append({"w": jax.random.uniform(k, (d_in, d_out), jnp.float32, -bound, bound),
                       "b": jnp.zeros((d_out,), jnp.float32)})
    return layers


def mlp_apply(layers: Params, x: jax.Array, act: Callable[[jax.Array], jax.Array]) -> jax.Array:
    """float32 [M, out] of x float32 [M, in]; `act` between layers, linear output."""
    for i, layer in enumerate(layers):
        x = x @ layer["w"] + layer["b"][None, :]
        if i + 1 < len(layers):
            x = act(x)
    return x


def mlp_apply_parts(layers: Params, parts: list[tuple[jax.Array, bool]],
                    act: Callable[[jax.Array], jax.Array]) -> jax.Array:
    """mlp_apply on the concatenation of input blocks, built feature-major.

    parts: (array, feature_major) pairs in input order; a feature-major block is [d, M]
    (hash_encoding.encode_t), a point-major block is [M, d] (transposed here: the blocks
    passed point-major are a few features wide). The blocks are stacked into one [sum d, M]
    input and the first layer is one matmul contracting its first axis: one [M, hidden]
    product instead of one per block plus their sums (README, Benchmarks). Returns float32
    [M, out].
    """
    first = layers[0]
    blocks = [arr if feature_major else arr.T for arr, feature_major in parts]
    rows = sum(b.shape[0] for b in blocks)
    if rows != first["w"].shape[0]:
        raise ValueError(f"MLP input blocks have {rows} features, the first layer takes "
                         f"{first['w'].shape[0]}")
    x = blocks[0] if len(blocks) == 1 else jnp.concatenate(blocks, axis=0)
    h = jax.lax.dot_general(x, first["w"], (((0,), (0,)), ((), ()))) + first["b"][None, :]
    if len(layers) == 1:
        return h
    return mlp_apply(layers[1:], act(h), act)


def softplus_beta(beta: float) -> Callable[[jax.Array], jax.Array]:
    """Softplus(beta x) / beta: a smooth ReLU whose second derivative the eikonal term needs.

    Written as max(z, 0) + log(1 + exp(-|z|)), z = beta x: XLA's CPU log1p costs 1.6x its
    log, and jax.nn.softplus's derivative goes through logaddexp's (on 196k x 128 values
    on a 2-core EPYC, three runs: value 33-41 against 24-47 ms, no clear gain; gradient
    43-48 -> 8-10 ms). log(1 + e) differs from log1p(e) by at most half an ulp of 1
    (absolute: 6e-8 in z, 6e-10 in x at beta = 100). The two branches are selects, not max
    and abs, whose derivatives at z = 0 would give a slope of 0 there instead of
    sigmoid(0) = 1/2; elsewhere the derivatives are the sigmoid forms.
    """
    def act(x: jax.Array) -> jax.Array:
        z = beta * x
        positive = z > 0.0
        return (jnp.where(positive, z, 0.0)
                + jnp.log(1.0 + jnp.exp(jnp.where(positive, -z, z)))) / beta
    return act


def fibonacci_sphere(n: int) -> np.ndarray:
    """float64 [n, 3] near-uniform unit directions (golden-angle spiral)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def sdf_geometric_init(key: jax.Array, *, n_pos: int, n_feat: int, hidden: int, layers: int,
                       n_out: int, radius: float, inside_out: bool,
                       plane: tuple[float, float, float, float] | None = None) -> Params:
    """SDF MLP initialised to a sphere of `radius` (geometric init, after Atzmon & Lipman).

    Input is [x_n (n_pos = 3), grid features (n_feat)]; output is [sdf, n_out - 1 features].
    The grid-feature columns of the first layer start at zero so the sphere comes from x_n.
    With one hidden layer the units come in +-u pairs over near-uniform directions u, so
    sum_j |u_j . x| = (hidden / 4) |x| almost exactly (a near-perfect sphere, not SAL's noisy
    random one); deeper MLPs use SAL's random init. inside_out=False gives |x| - r (negative
    inside, the object convention); inside_out=True gives r - |x| (positive inside), so
    cameras that look at a room from within start in free space.

    plane = (n_x, n_y, n_z, d), |n| = 1, gives the half-space SDF n . x - d instead (positive
    above the plane, up to the 1e-4 output-weight noise every init carries): the ground
    prior of outdoor scenes, whose cameras a sphere cannot hold.
    """
    dims = (n_pos + n_feat,) + (hidden,) * layers + (n_out,)
    keys = jax.random.split(key, len(dims))
    if plane is not None:
        return _plane_init(keys[1], dims=dims, n_pos=n_pos, plane=plane)
    out = []
    for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:])):
        if i + 1 < len(dims) - 1:  # hidden layers
            w = jax.random.normal(keys[i], (d_in, d_out), jnp.float32) * math.sqrt(2.0 / d_out)
            if i == 0:
                w = w.at[n_pos:].set(0.0)
                if layers == 1 and n_pos == 3 and hidden % 2 == 0:
                    u = fibonacci_sphere(hidden // 2)
                    w = w.at[:3].set(jnp.asarray(np.concatenate([u, -u]).T, jnp.float32))
            out.append({"w": w, "b": jnp.zeros((d_out,), jnp.float32)})
            continue
        w = jax.random.normal(keys[i], (d_in, d_out), jnp.float32) * 1e-4
        if layers == 1 and n_pos == 3 and hidden % 2 == 0:
            c = 4.0 / hidden  # sum over pairs of |u . x| is (hidden / 2) * |x| / 2
        else:
            c = math.sqrt(math.pi) / math.sqrt(d_in)
        w = w.at[:, 0].add(c)
        b = jnp.zeros((d_out,), jnp.float32).at[0].set(-radius)
        if inside_out:
            w, b = w.at[:, 0].multiply(-1.0), b.at[0].multiply(-1.0)
        out.append({"w": w, "b": b})
    return out


def _plane_init(key: jax.Array, *, dims: tuple[int, ...], n_pos: int,
                plane: tuple[float, float, float, float]) -> Params:
    """One hidden layer of +-(n . x - d - o_k) unit pairs: softplus(u) - softplus(-u) = u
    exactly, so the SDF is the plane for any beta; the offsets o_k (spread over the box,
    summing to zero) put every pair's kink elsewhere, so the units do not stay identical."""
    if len(dims) != 3 or n_pos != 3 or dims[1] % 2:
        raise ValueError("the ground-plane SDF init needs field.sdf_layers = 1, an even "
                         f"field.sdf_hidden and 3-d positions, got hidden dims {dims[1:-1]}")
    n = np.asarray(plane[:3], np.float64)
    if not np.isclose(np.linalg.norm(n), 1.0, atol=1e-3):
        raise ValueError(f"ground plane normal must be a unit vector, got {plane[:3]}")
    d_in, hidden, d_out = dims
    pairs = hidden // 2
    offsets = np.linspace(-1.0, 1.0, pairs)
    sign = np.concatenate([np.ones(pairs), -np.ones(pairs)])
    w1 = np.zeros((d_in, hidden))
    w1[:3] = n[:, None] * sign[None, :]
    b1 = sign * (-float(plane[3]) - np.concatenate([offsets, offsets]))
    w2 = np.zeros((hidden, d_out))
    w2[:, 0] = sign / pairs
    b2 = np.zeros(d_out)
    b2[0] = offsets.mean()
    noise = jax.random.normal(key, (hidden, d_out), jnp.float32) * 1e-4  # key may be traced
    return [{"w": jnp.asarray(w1, jnp.float32), "b": jnp.asarray(b1, jnp.float32)},
            {"w": jnp.asarray(w2, jnp.float32) + noise, "b": jnp.asarray(b2, jnp.float32)}]


def sh_encoding(dirs: jax.Array, degree: int) -> jax.Array:
    """Real spherical harmonics float32 [M, degree^2] of unit directions float32 [M, 3].

    `degree` counts bands (l = 0 .. degree - 1), as in Instant-NGP (degree 4 = 16 values).
    """
    if not 1 <= degree <= 4:
        raise ValueError(f"field.dir_degree must be 1..4 (bands of SH), got {degree}")
    x, y, z = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    out = [jnp.full_like(x, 0.28209479177387814)]
    if degree > 1:
        out += [-0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x]
    if degree > 2:
        x2, y2, z2 = x * x, y * y, z * z
        out += [1.0925484305920792 * x * y, -1.0925484305920792 * y * z,
                0.94617469575755997 * z2 - 0.31539156525251999, -1.0925484305920792 * x * z,
                0.54627421529603959 * (x2 - y2)]
    if degree > 3:
        out += [0.59004358992664352 * y * (3.0 * x2 - y2), 2.8906114426405538 * x * y * z,
                0.45704579946446572 * y * (5.0 * z2 - 1.0), 0.3731763325901154 * z * (5.0 * z2 - 3.0),
                0.45704579946446572 * x * (5.0 * z2 - 1.0), 1.4453057213202769 * z * (x2 - y2),
                0.59004358992664352 * x * (x2 - 3.0 * y2)]
    return jnp.stack(out, axis=-1)


def mlp_flops(dims: tuple[int, ...]) -> int:
    """Multiply-add FLOPs of one forward pass of one sample (2 * in * out per layer)."""
    d = np.asarray(dims)
    return int(2 * (d[:-1] * d[1:]).sum())
