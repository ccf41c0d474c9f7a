"""Mesh-extraction timings: coarse-to-fine SDF grid + marching cubes at 256^3 and 512^3.

Run:  python experiments/bench_geometry.py [--resolutions 256,512] [--dense]
Prints JSON. The SDF is a reference-size field when panrecon_jax.field.hash_encoding is
importable (hash grid L=16, F=2, T=2^19, 16 -> 2048, as configs/base.py; SDF head 1 x 128
Softplus(100)) on top of an analytic room (walls, floor, a table, a sphere) so that the
surface has room-like area; otherwise the analytic room plus a same-width MLP on a sine
encoding. `sdf_kind` says which. Timings are warm (the chunk query is compiled first).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from panrecon_jax.data.scene import SceneNorm
from panrecon_jax.geometry.grid import evaluate_grid, grid_spec
from panrecon_jax.geometry.mesh import mesh_from_grid

# a 6 x 5 x 3 m room
ROOM_MIN, ROOM_MAX = np.array([0.0, 0.0, 0.0]), np.array([6.0, 5.0, 3.0])


def room_norm() -> SceneNorm:
    center = (ROOM_MIN + ROOM_MAX) / 2
    return SceneNorm(center, float((ROOM_MAX - ROOM_MIN).max() / 2 * 1.1), ROOM_MIN, ROOM_MAX)


def _room_sdf(x):
    """Analytic room in normalised coords: inside of the walls, a table top, a sphere."""
    norm = room_norm()
    half = jnp.asarray((ROOM_MAX - ROOM_MIN) / 2 / norm.scale, jnp.float32)[None, :]
    walls = jnp.min(half - jnp.abs(x), axis=-1)  # positive inside the room
    q = jnp.abs(x - jnp.array([[0.2, 0.1, -0.2]])) - jnp.array([[0.25, 0.15, 0.02]])
    table = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1) + jnp.minimum(q.max(-1), 0.0)
    ball = jnp.linalg.norm(x - jnp.array([[-0.4, -0.3, -0.3]]), axis=-1) - 0.12
    return jnp.minimum(jnp.minimum(walls, table), ball)


def _mlp_head(key, in_dim, hidden=128):
    k1, k2 = jax.random.split(key)
    w1 = jax.random.normal(k1, (in_dim, hidden)) / np.sqrt(in_dim)
    w2 = jax.random.normal(k2, (hidden, 1)) / np.sqrt(hidden)
    return dict(w1=w1, b1=jnp.zeros((hidden,)), w2=w2)


def _head(p, feats):
    h = jax.nn.softplus(100.0 * (feats @ p["w1"] + p["b1"][None, :])) / 100.0
    return (h @ p["w2"])[:, 0]


def make_sdf(key):
    """(sdf_fn(params, x_n), params, kind): reference-size hash-grid SDF if available."""
    try:
        from panrecon_jax.field import hash_encoding as he
        spec = he.GridSpec(levels=16, features=2, log2_table=19, base_res=16, max_res=2048)
        k1, k2 = jax.random.split(key)
        params = dict(table=he.init_table(k1, spec), head=_mlp_head(k2, spec.out_dim + 3))

        def sdf(params, x):
            feats = he.encode(params["table"], (x + 1.0) / 2.0, spec)
            return _room_sdf(x) + 0.01 * _head(params["head"], jnp.concatenate([x, feats], -1))

        sdf(params, jnp.zeros((4, 3)))  # fails here if the API moved
        return sdf, params, "hash_grid_L16_F2_T2^19_16-2048_mlp128 + analytic room"
    except (ImportError, AttributeError, TypeError, ValueError):
        freqs = 2.0 ** jnp.arange(5)
        params = dict(head=_mlp_head(key, 3 + 30))

        def sdf(params, x):
            ang = x[:, :, None] * freqs[None, None, :]
            enc = jnp.concatenate([x, jnp.sin(ang).reshape(-1, 15),
                                   jnp.cos(ang).reshape(-1, 15)], -1)
            return _room_sdf(x) + 0.01 * _head(params["head"], enc)

        return sdf, params, "analytic room + sine-encoding mlp128 (no hash grid found)"


def time_extraction(sdf, params, norm, resolution, *, chunk, block, margin, dense=False):
    t0 = time.perf_counter()
    spec = grid_spec(norm, resolution=resolution, block=block)
    grid = evaluate_grid(sdf, spec, chunk=chunk, margin=margin, coarse_to_fine=not dense,
                         params=params)
    t1 = time.perf_counter()
    mesh = mesh_from_grid(grid, sdf, norm, chunk=chunk, min_fragment_frac=0.01, params=params)
    t2 = time.perf_counter()
    total = int(np.prod(spec.shape))
    return dict(total_s=t2 - t0, grid_s=t1 - t0, mc_and_normals_s=t2 - t1,
                grid_shape=list(spec.shape), queries=grid.num_queries,
                query_frac=grid.num_queries / total, vertices=len(mesh.vertices),
                faces=len(mesh.faces))


def run_geometry_benchmarks(resolutions=(256, 512), *, chunk=65536, block=4, margin=1.5,
                            dense=False) -> dict:
    """Warm mesh-extraction timings; keys mesh_extract_s_<res> plus details per resolution."""
    sdf, params, kind = make_sdf(jax.random.PRNGKey(0))
    norm = room_norm()
    t0 = time.perf_counter()
    time_extraction(sdf, params, norm, 24, chunk=chunk, block=block, margin=margin)  # compile
    out = dict(sdf_kind=kind, backend=jax.default_backend(), chunk=chunk, block=block,
               margin=margin, compile_s=time.perf_counter() - t0)
    for res in resolutions:
        r = time_extraction(sdf, params, norm, res, chunk=chunk, block=block, margin=margin)
        out[f"mesh_extract_s_{res}"] = r["total_s"]
        out[f"detail_{res}"] = r
        if dense:
            d = time_extraction(sdf, params, norm, res, chunk=chunk, block=block, margin=margin,
                                dense=True)
            out[f"mesh_extract_dense_s_{res}"] = d["total_s"]
            out[f"detail_dense_{res}"] = d
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolutions", default="256,512")
    ap.add_argument("--chunk", type=int, default=65536)
    ap.add_argument("--dense", action="store_true", help="also time the dense grid")
    a = ap.parse_args()
    res = tuple(int(r) for r in a.resolutions.split(","))
    print(json.dumps(run_geometry_benchmarks(res, chunk=a.chunk, dense=a.dense), indent=2))
