"""The neural field's public API: init, SDF queries, per-point heads, ray and image rendering.

Params are a plain nested dict (no Flax modules):
  {'grid': {'geometry', 'color'[, 'semantic', 'instance']}: hash tables float32 [rows, F],
   'sdf', 'color'[, 'instance']: MLPs (heads.py)[, 'semantic': {'distill', 'classify'}: MLPs],
   'xi': {'s0': float32 []}}
Stage 1 params hold no semantic / instance entries at all, so they cost nothing.

Points are normalised, x_n in [-1, 1]^3 (SceneNorm); the SDF is in normalised units (metres /
scale), positive in free space. Heads follow the paper:
  s, geo = h_s([x_n, Psi_G])            (x_n is fed too, so the SDF can start as a sphere)
  n = ds/dx_n
  c = h_c(Psi_C, SH(view dir), n/|n|)   sigmoid, in [0, 1]
  v = distill(Psi_S, stop_grad(Psi_G))    labels do not bend geometry
  l_s = classify(v)                     (l_s, v) = h_s(Psi_S, Psi_G), h_s = classify o distill
  l_i = h_ins(Psi_I)                    slot 0 = "none"
Semantic logits have num_classes + 1 columns so a column index IS the class id; column 0
(unknown) is pinned at -1e4 and never predicted.

The class logits are a nonlinear function OF the distilled DINO feature v, not a sibling
output of one layer, because that is what propagates labels: the paper distils the PCA'd
DINOv2 features "to the intermediate layers of the semantic branch" and "the classifier is
MLP, and the input is the feature co-supervised by DINOv2 and semantic labels". Points
unknown in every frame still get v from the feature loss, and the classifier, trained where
labels exist, maps it to a class. How much of the class gradient reaches v is
field.semantic_feature_grad: 1 (the default) is the paper's co-supervision; 0 trains the
classifier on detached v. Detaching propagated labels best with the oracle features that
encode the GT class (experiments/label_propagation.py), but with features computed from
pixels alone, v carries too little class information: room seed 0 of the honest benchmark
scored 2D mIoU 31.4 detached against 82.2 co-supervised (docs/method.md).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from panrecon_jax.field import heads, render, sampling
from panrecon_jax.field.hash_encoding import GridSpec, encode_t, init_table
from panrecon_jax.field.rays import Rays, image_rays
from panrecon_jax.field.sampling import SamplingSpec

UNKNOWN_LOGIT = -1e4  # semantic column 0 (unknown): never the argmax, ~0 probability
BACKGROUNDS = ("none", "sky")


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    """config.field as a hashable value (a static argument of jitted functions)."""

    geometry: GridSpec
    color: GridSpec
    semantic: GridSpec
    instance: GridSpec
    sampling: SamplingSpec
    sdf_hidden: int
    sdf_layers: int
    geo_feature_dim: int
    softplus_beta: float
    color_hidden: int
    color_layers: int
    dir_degree: int
    semantic_hidden: int
    semantic_layers: int
    instance_hidden: int
    instance_layers: int
    feature_dim: int
    max_instances: int
    init_s0: float
    sphere_init_radius: float
    sphere_inside_out: bool
    sky_hidden: int  # width of the sky head's hidden layers (background = "sky")
    sky_layers: int  # hidden layers of the sky head; 0 = one linear layer of SH(view dir)
    semantic_feature_grad: float = 1.0
    background: str = "none"  # none | sky: rays that hit nothing take a learned colour of their direction
    label_samples: int = 0  # label heads at the top-k weighted samples of a ray (0 = all)
    grad_samples: int = 0  # SDF gradient (normals, eikonal) and colour at the top-k (0 = all)

    @classmethod
    def from_config(cls, cfg) -> "FieldSpec":
        """From config.field (a ConfigDict); a FieldSpec passes through unchanged."""
        if isinstance(cfg, FieldSpec):
            return cfg
        try:
            return cls(
                geometry=GridSpec.from_config(cfg.geometry), color=GridSpec.from_config(cfg.color),
                semantic=GridSpec.from_config(cfg.semantic),
                instance=GridSpec.from_config(cfg.instance),
                sampling=SamplingSpec.from_config(cfg.sampling),
                sdf_hidden=int(cfg.sdf_hidden), sdf_layers=int(cfg.sdf_layers),
                geo_feature_dim=int(cfg.geo_feature_dim), softplus_beta=float(cfg.softplus_beta),
                color_hidden=int(cfg.color_hidden), color_layers=int(cfg.color_layers),
                dir_degree=int(cfg.dir_degree), semantic_hidden=int(cfg.semantic_hidden),
                semantic_layers=int(cfg.semantic_layers), instance_hidden=int(cfg.instance_hidden),
                instance_layers=int(cfg.instance_layers), feature_dim=int(cfg.feature_dim),
                max_instances=int(cfg.max_instances), init_s0=float(cfg.init_s0),
                sphere_init_radius=float(cfg.sphere_init_radius),
                sphere_inside_out=bool(cfg.sphere_inside_out),
                sky_hidden=int(cfg.sky_hidden), sky_layers=int(cfg.sky_layers),
                # no feature propagation: the class loss trains v end to end (no distillation)
                semantic_feature_grad=(float(cfg.semantic_feature_grad)
                                       if bool(cfg.feature_propagation) else 1.0),
                background=str(cfg.background),
                label_samples=int(cfg.label_samples),
                grad_samples=int(cfg.grad_samples))
        except (AttributeError, KeyError) as e:
            raise ValueError(f"config.field is missing a key: {e}") from None

    def __post_init__(self):
        if self.background not in BACKGROUNDS:
            raise ValueError(f"config.field.background must be one of {BACKGROUNDS}, "
                             f"got {self.background!r}")

    def sky_dims(self) -> tuple[int, ...]:
        """SH(view dir) -> sky_layers x sky_hidden (ReLU) -> rgb logits; 0 layers = linear.

        Hidden layers let the sky change fast across the horizon, as skies do, but they can
        also paint what lies above the LiDAR's reach as sky (docs/method.md)."""
        return (self.dir_degree ** 2,) + (self.sky_hidden,) * self.sky_layers + (3,)

    def sdf_dims(self) -> tuple[int, ...]:
        return (3 + self.geometry.out_dim,) + (self.sdf_hidden,) * self.sdf_layers + \
            (1 + self.geo_feature_dim,)

    def color_dims(self) -> tuple[int, ...]:
        return (self.color.out_dim + self.dir_degree ** 2 + 3,) + \
            (self.color_hidden,) * self.color_layers + (3,)

    def distill_dims(self) -> tuple[int, ...]:
        """[Psi_S, Psi_G] -> semantic_layers x semantic_hidden -> v (feature_dim)."""
        return (self.semantic.out_dim + self.geometry.out_dim,) + \
            (self.semantic_hidden,) * self.semantic_layers + (self.feature_dim,)

    def classifier_dims(self, num_classes: int) -> tuple[int, ...]:
        """v -> one hidden layer of semantic_hidden -> logits of classes 1..C."""
        return (self.feature_dim, self.semantic_hidden, num_classes)

    def instance_dims(self) -> tuple[int, ...]:
        return (self.instance.out_dim,) + (self.instance_hidden,) * self.instance_layers + \
            (self.max_instances,)


def init_field(key: jax.Array, field_cfg, *, num_classes: int = 0, num_instances: int = 0,
               labels: bool = False,
               ground_plane: tuple[float, float, float, float] | None = None) -> dict:
    """Params of a fresh field (SDF a sphere); label branches only when labels=True.

    num_classes C (ids 1..C); num_instances = instance slots incl. slot 0 (0 = field_cfg's
    max_instances). ground_plane (n_x, n_y, n_z, d) in normalised units, |n| = 1: the SDF
    starts as n . x_n - d instead (data/ground.py).
    """
    plane = None if ground_plane is None else tuple(float(v) for v in ground_plane)
    return _init_fn(FieldSpec.from_config(field_cfg), int(num_classes), int(num_instances),
                    bool(labels), plane)(key)


@functools.lru_cache(maxsize=16)
def _init_fn(spec: FieldSpec, num_classes: int, num_instances: int, labels: bool,
             plane: tuple[float, float, float, float] | None):
    """init_field as one jitted function (op-by-op init compiles dozens of tiny kernels)."""
    return jax.jit(functools.partial(_init, spec=spec, num_classes=num_classes,
                                     num_instances=num_instances, labels=labels, plane=plane))


def _init(key: jax.Array, *, spec: FieldSpec, num_classes: int, num_instances: int,
          labels: bool, plane: tuple[float, float, float, float] | None) -> dict:
    k = jax.random.split(key, 8)
    params = {
        "grid": {"geometry": init_table(k[0], spec.geometry), "color": init_table(k[1], spec.color)},
        "sdf": heads.sdf_geometric_init(
            k[2], n_pos=3, n_feat=spec.geometry.out_dim, hidden=spec.sdf_hidden,
            layers=spec.sdf_layers, n_out=1 + spec.geo_feature_dim,
            radius=spec.sphere_init_radius, inside_out=spec.sphere_inside_out, plane=plane),
        "color": heads.mlp_init(k[3], spec.color_dims()),
        "xi": {"s0": jnp.asarray(spec.init_s0, jnp.float32)},
    }
    if spec.background == "sky":
        params["sky"] = heads.mlp_init(k[5], spec.sky_dims())
    if labels:
        params = add_label_branches(k[4], params, spec, num_classes=num_classes,
                                    num_instances=num_instances)
    return params


def add_label_branches(key: jax.Array, params: dict, field_cfg, *, num_classes: int,
                       num_instances: int = 0) -> dict:
    """Params with fresh semantic and instance volumes and heads added (stage 1 -> stage 2)."""
    spec = FieldSpec.from_config(field_cfg)
    if num_classes < 1:
        raise ValueError(f"label branches need num_classes >= 1, got {num_classes}")
    n_inst = num_instances or spec.max_instances
    if n_inst != spec.max_instances:
        spec = dataclasses.replace(spec, max_instances=n_inst)
    k = jax.random.split(key, 4)
    out = {**params, "grid": dict(params["grid"])}
    out["grid"]["semantic"] = init_table(k[0], spec.semantic)
    out["grid"]["instance"] = init_table(k[1], spec.instance)
    k_dis, k_cls = jax.random.split(k[2])
    out["semantic"] = {"distill": heads.mlp_init(k_dis, spec.distill_dims()),
                       "classify": heads.mlp_init(k_cls, spec.classifier_dims(num_classes))}
    out["instance"] = heads.mlp_init(k[3], spec.instance_dims())
    return out


def has_labels(params: dict) -> bool:
    return "semantic" in params and "instance" in params


def _to01(x_n: jax.Array) -> jax.Array:
    return (x_n + 1.0) * 0.5


def _geometry(params: dict, x_n: jax.Array, spec: FieldSpec):
    """(sdf [M], geo features [M, geo_feature_dim], Psi_G feature-major [L*F, M])."""
    psi_g = encode_t(params["grid"]["geometry"], _to01(x_n), spec.geometry)  # [L*F, M]
    out = heads.mlp_apply_parts(params["sdf"], [(x_n, False), (psi_g, True)],
                                heads.softplus_beta(spec.softplus_beta))
    return out[:, 0], out[:, 1:], psi_g


def sdf(params: dict, x_n: jax.Array, field_cfg) -> jax.Array:
    """float32 [M] SDF (normalised units, positive in free space) at x_n float32 [M, 3].

    For meshing and sphere tracing; jit it with field_cfg closed over (or as a FieldSpec).
    """
    return _geometry(params, x_n, FieldSpec.from_config(field_cfg))[0]


def sdf_and_grad(params: dict, x_n: jax.Array, field_cfg):
    """(sdf float32 [M], ds/dx_n float32 [M, 3]) — one backward pass for the whole batch."""
    spec = FieldSpec.from_config(field_cfg)
    f = lambda x: (lambda s, g, p: (jnp.sum(s), (s, g, p)))(*_geometry(params, x, spec))
    grad, (s, _, _) = jax.grad(f, has_aux=True)(x_n)
    return s, grad


def query(params: dict, x_n: jax.Array, dirs_n: jax.Array, field_cfg, *,
          labels: bool = False) -> dict:
    """Every head at points x_n float32 [M, 3], viewed along dirs_n float32 [M, 3] (any length;
    a zero one looks at the point from outside, against the SDF gradient: mesh vertices).

    Returns sdf [M], grad [M, 3] (ds/dx_n), rgb [M, 3] in [0, 1] and, with labels,
    semantic_logits [M, C + 1] (column = class id), feature [M, D], instance_logits [M, I].
    """
    spec = FieldSpec.from_config(field_cfg)

    def geo(x):
        s, g, p = _geometry(params, x, spec)
        return jnp.sum(s), (s, g, p)

    grad, (s, _, psi_g) = jax.grad(geo, has_aux=True)(x_n)
    normal = _unit_normal(grad)
    view = jnp.where(jnp.any(dirs_n != 0, axis=-1, keepdims=True), _unit(dirs_n), -normal)
    psi_c = encode_t(params["grid"]["color"], _to01(x_n), spec.color)
    rgb = jax.nn.sigmoid(heads.mlp_apply_parts(
        params["color"], [(psi_c, True), (heads.sh_encoding(view, spec.dir_degree), False),
                          (normal, False)], jax.nn.relu))
    out = {"sdf": s, "grad": grad, "rgb": rgb}
    if labels:
        out.update(label_heads(params, x_n, spec, psi_g=psi_g))
    return out


def label_heads(params: dict, x_n: jax.Array, field_cfg, *,
                psi_g: jax.Array | None = None) -> dict:
    """semantic_logits [M, C + 1], feature [M, D], instance_logits [M, I] at x_n [M, 3].

    psi_g: the geometry encoding at x_n if already computed (feature-major [L*F, M]); it
    reaches the distiller detached either way, so labels never bend the geometry.
    """
    spec = FieldSpec.from_config(field_cfg)
    if not has_labels(params):
        raise ValueError("label heads need params with semantic and instance branches "
                         "(init_field(labels=True) or add_label_branches)")
    if psi_g is None:
        psi_g = encode_t(params["grid"]["geometry"], _to01(x_n), spec.geometry)
    psi_s = encode_t(params["grid"]["semantic"], _to01(x_n), spec.semantic)
    feature = heads.mlp_apply_parts(
        params["semantic"]["distill"],
        [(psi_s, True), (jax.lax.stop_gradient(psi_g), True)], jax.nn.relu)
    logits = heads.mlp_apply(params["semantic"]["classify"],
                             scale_grad(feature, spec.semantic_feature_grad), jax.nn.relu)
    psi_i = encode_t(params["grid"]["instance"], _to01(x_n), spec.instance)
    return {"semantic_logits": jnp.concatenate(
                [jnp.full_like(logits[:, :1], UNKNOWN_LOGIT), logits], axis=-1),
            "feature": feature,
            "instance_logits": heads.mlp_apply_parts(params["instance"], [(psi_i, True)],
                                                     jax.nn.relu)}


def scale_grad(x: jax.Array, factor: float) -> jax.Array:
    """x in the forward pass; its gradient times `factor` (0: stop_gradient, 1: identity)."""
    if factor == 1.0:
        return x
    x_stop = jax.lax.stop_gradient(x)
    return x_stop if factor == 0.0 else x_stop + factor * (x - x_stop)


def _at_samples(fn, rays: Rays, t: jax.Array) -> dict:
    """fn(x [R*S, 3], dirs [R*S, 3]) -> dict at samples t [R, S] of rays, reshaped to [R, S, ...]."""
    r, s = t.shape
    x = rays.origin[:, None, :] + t[..., None] * rays.direction[:, None, :]
    d = jnp.broadcast_to(rays.direction[:, None, :], x.shape)
    q = fn(x.reshape(r * s, 3), d.reshape(r * s, 3))
    return {k: v.reshape((r, s) + v.shape[1:]) for k, v in q.items()}


def _query_rays(params, rays: Rays, t: jax.Array, spec: FieldSpec, labels: bool) -> dict:
    """query() at samples t [R, S] of rays; every output reshaped to [R, S, ...]."""
    return _at_samples(lambda x, d: query(params, x, d, spec, labels=labels), rays, t)


def _samples_and_query(rays: Rays, key: jax.Array | None, spec: FieldSpec, xi: jax.Array,
                       query_at) -> tuple[jax.Array, dict]:
    """(t [R, S] sorted metres, query_at's dict at t, each [R, S, ...]): coarse samples, then
    importance samples drawn from the coarse weights (detached). query_at(t) -> dict with
    at least "sdf" [R, S']."""
    sp = spec.sampling
    k_coarse, k_imp = (None, None) if key is None else jax.random.split(key)
    t = sampling.coarse_samples(rays, k_coarse, sp)
    q = query_at(t)
    if sp.n_importance:
        w_c = render.weights_from_alpha(render.neus_alpha(jax.lax.stop_gradient(q["sdf"]),
                                                          jax.lax.stop_gradient(xi)))
        t_i = sampling.importance_samples(t, w_c, sp.n_importance, k_imp)
        q_i = query_at(t_i)
        t = jnp.concatenate([t, t_i], axis=-1)
        order = jnp.argsort(t, axis=-1)
        t = jnp.take_along_axis(t, order, axis=-1)
        q = {k: _take_samples(jnp.concatenate([q[k], q_i[k]], axis=1), order) for k in q}
    return t, q


def _label_top(spec: FieldSpec, labels: bool) -> bool:
    """Whether the label heads run only at each ray's label_samples heaviest samples."""
    sp = spec.sampling
    return labels and 0 < spec.label_samples < sp.n_band + sp.n_uniform + sp.n_importance


def _grad_top(spec: FieldSpec) -> bool:
    """Whether the SDF gradient and the colour run only at each ray's grad_samples heaviest
    samples: the point-derivative passes dominate the step (docs/method.md)."""
    sp = spec.sampling
    return 0 < spec.grad_samples < sp.n_band + sp.n_uniform + sp.n_importance


def _sdf_at(params: dict, spec: FieldSpec, labels: bool):
    """query_at(x, dirs) for _at_samples: the SDF alone (with the label heads if labels)."""
    def at(x, _):
        s, _, psi_g = _geometry(params, x, spec)
        out = {"sdf": s}
        if labels:
            out.update(label_heads(params, x, spec, psi_g=psi_g))
        return out
    return at


def _shade_top(params: dict, rays: Rays, t: jax.Array, w: jax.Array, acc: jax.Array,
               spec: FieldSpec) -> dict:
    """rgb [R, 3], normal [R, 3] and grad [R, K, 3] from the K = grad_samples heaviest
    samples of weights w [R, S]: the colour is their composite scaled (detached) to the
    ray's whole opacity acc [R], so dropping the light samples does not darken it."""
    _, top = jax.lax.top_k(jax.lax.stop_gradient(w), spec.grad_samples)
    w_top = jnp.take_along_axis(w, top, axis=-1)
    q = _at_samples(lambda x, d: query(params, x, d, spec), rays,
                    jnp.take_along_axis(t, top, axis=-1))
    kept = jax.lax.stop_gradient(acc / jnp.maximum(jnp.sum(w_top, axis=-1), 1e-6))
    return {"rgb": render.composite(w_top, q["rgb"]) * kept[:, None],
            "normal": render.composite(w_top, _unit_normal(q["grad"])), "grad": q["grad"]}


def _composite_labels(params: dict, rays: Rays, t: jax.Array, w: jax.Array, q: dict,
                      spec: FieldSpec) -> dict:
    """semantic [R, C + 1], instance [R, I] (softmax, composited with DETACHED weights w
    [R, S]), feature [R, D] and instance_feature [R, I]; the heads at every sample (from q)
    or at the label_samples heaviest (_label_top)."""
    w_det = jax.lax.stop_gradient(w)
    if _label_top(spec, True):
        w_det, top = jax.lax.top_k(w_det, spec.label_samples)
        q = _at_samples(lambda x, _: label_heads(params, x, spec), rays,
                        jnp.take_along_axis(t, top, axis=-1))
    return {"semantic": render.composite(w_det, jax.nn.softmax(q["semantic_logits"], axis=-1)),
            "instance": render.composite(w_det, jax.nn.softmax(q["instance_logits"], axis=-1)),
            "feature": render.composite(w_det, q["feature"]),
            # the instance head's raw outputs as an embedding (contrastive baseline, train/step.py)
            "instance_feature": render.composite(w_det, q["instance_logits"])}


def render_rays(params: dict, rays: Rays, key: jax.Array | None, field_cfg, *,
                labels: bool = False, train: bool = False) -> dict:
    """Volume-render R rays (paper eq. 1 with NeuS alpha); pure and jit-friendly.

    key: sample jitter when train=True (None or train=False: deterministic sample positions).
    Returns per ray: depth [R] metres z-depth, rgb [R, 3], acc [R] (opacity), normal [R, 3]
    (composited unit normal, normalised frame = world axes); with labels semantic [R, C + 1]
    and instance [R, I] (composited softmax probabilities, DETACHED weights) and feature [R, D].
    Per sample: t [R, S] metres, weights [R, S], sdf [R, S] (normalised); grad [R, K, 3] at
    the K = grad_samples heaviest samples (all S when grad_samples is 0).
    """
    spec = FieldSpec.from_config(field_cfg)
    heads_everywhere = labels and not _label_top(spec, labels)
    xi = render.inv_s(params["xi"]["s0"])
    if _grad_top(spec):
        query_at = lambda t: _at_samples(_sdf_at(params, spec, heads_everywhere), rays, t)
    else:
        query_at = lambda t: _query_rays(params, rays, t, spec, heads_everywhere)
    t, q = _samples_and_query(rays, key if train else None, spec, xi, query_at)
    w = render.weights_from_alpha(render.neus_alpha(q["sdf"], xi))
    acc = jnp.sum(w, axis=-1)
    if _grad_top(spec):
        shaded = _shade_top(params, rays, t, w, acc, spec)
    else:
        shaded = {"rgb": render.composite(w, q["rgb"]),
                  "normal": render.composite(w, _unit_normal(q["grad"])), "grad": q["grad"]}
    rgb = shaded["rgb"]
    if "sky" in params:
        rgb = rgb + (1.0 - acc)[:, None] * sky_color(params, rays.direction, spec)
    out = {
        "depth": render.composite_scalar(w, render.interval_midpoints(t)),
        "rgb": rgb,
        "acc": acc,
        "normal": shaded["normal"],
        "t": t, "weights": w, "sdf": q["sdf"], "grad": shaded["grad"],
    }
    if labels:
        out.update(_composite_labels(params, rays, t, w, q, spec))
    return out


def render_label_rays(params: dict, rays: Rays, key: jax.Array | None, field_cfg, *,
                      train: bool = False) -> dict:
    """render_rays' label outputs (semantic, instance, feature, instance_feature) on a FIXED
    geometry: the samples and weights come from the SDF alone, detached (no SDF gradient,
    no colour), so a step that trains only the label branches skips the geometry's
    backward passes (train.stage2_frozen). Also returns depth [R] metres and weights [R, S]."""
    spec = FieldSpec.from_config(field_cfg)
    fixed = jax.lax.stop_gradient({k: params[k] for k in ("sdf", "xi")})
    geometry = jax.lax.stop_gradient(params["grid"]["geometry"])
    frozen = {**params, **fixed, "grid": {**params["grid"], "geometry": geometry}}
    at = _sdf_at(frozen, spec, labels=not _label_top(spec, True))
    query_at = lambda t: _at_samples(at, rays, t)

    xi = render.inv_s(fixed["xi"]["s0"])
    t, q = _samples_and_query(rays, key if train else None, spec, xi, query_at)
    w = render.weights_from_alpha(render.neus_alpha(q["sdf"], xi))
    return {"depth": render.composite_scalar(w, render.interval_midpoints(t)), "weights": w,
            **_composite_labels(params, rays, t, w, q, spec)}


def sky_color(params: dict, dirs: jax.Array, field_cfg) -> jax.Array:
    """float32 [R, 3] in [0, 1]: the background of rays dirs [R, 3] (any length) that pass
    through everything; outdoor scenes have a sky no depth sensor returns."""
    spec = FieldSpec.from_config(field_cfg)
    return jax.nn.sigmoid(heads.mlp_apply(params["sky"],
                                          heads.sh_encoding(_unit(dirs), spec.dir_degree),
                                          jax.nn.relu))


def _unit_normal(grad: jax.Array) -> jax.Array:
    """grad [..., 3] of the SDF as a unit normal (a zero gradient stays near zero)."""
    return grad / jnp.maximum(jnp.linalg.norm(grad, axis=-1, keepdims=True), 1e-6)


def _unit(dirs: jax.Array) -> jax.Array:
    """dirs [..., 3] of any length as unit vectors (zero stays zero)."""
    return dirs / jnp.maximum(jnp.linalg.norm(dirs, axis=-1, keepdims=True), 1e-12)


def _take_samples(v: jax.Array, order: jax.Array) -> jax.Array:
    """v [R, S, ...] reordered along S by order int [R, S]."""
    idx = order.reshape(order.shape + (1,) * (v.ndim - 2))
    return jnp.take_along_axis(v, idx, axis=1)


# ---- whole images -----------------------------------------------------------------------

IMAGE_KEYS = ("depth", "rgb", "acc", "normal")
LABEL_KEYS = ("semantic", "instance", "feature")


@functools.lru_cache(maxsize=16)
def _ray_renderer(spec: FieldSpec, labels: bool):
    keys = IMAGE_KEYS + (LABEL_KEYS if labels else ())

    def run(params, rays):
        out = render_rays(params, rays, None, spec, labels=labels, train=False)
        return {k: out[k] for k in keys}

    return jax.jit(run)


def ray_renderer(field_cfg, *, labels: bool = False):
    """A cached, jitted fn(params, rays) -> dict of per-ray outputs (render_rays, eval mode).

    Keys: depth, rgb, acc, normal (+ semantic, instance, feature with labels). One compile per
    (field, labels, number of rays): call it with a fixed ray count (pad the last chunk).
    """
    return _ray_renderer(FieldSpec.from_config(field_cfg), bool(labels))


def render_image(params: dict, K: np.ndarray, c2w: np.ndarray, height: int, width: int,
                 norm, field_cfg, *, labels: bool = False, chunk: int = 4096) -> dict:
    """Render one view: dict of NumPy arrays [H, W, ...] (keys as render_rays' per-ray outputs).

    K float [3, 3], c2w float [4, 4] OpenCV camera-to-world in metres; norm a SceneNorm.
    depth is z-depth in metres, rgb in [0, 1], normal in world axes; with labels also
    semantic [H, W, C + 1] and instance [H, W, I] probabilities and feature [H, W, D].
    The image is rendered in fixed chunks (the last padded), so any image size and any
    number of views compile once per (field, labels, chunk).
    """
    spec = FieldSpec.from_config(field_cfg)
    if labels and not has_labels(params):
        raise ValueError("render_image(labels=True) needs params with label branches")
    rays = image_rays(K, c2w, height, width, norm.center, float(norm.scale))
    n = height * width
    pad = (-n) % chunk
    padded = Rays(*(jnp.pad(a, ((0, pad),) + ((0, 0),) * (a.ndim - 1), mode="edge")
                    if a.ndim else a for a in rays))
    fn = _ray_renderer(spec, bool(labels))
    parts = []
    for i in range(0, n + pad, chunk):
        sl = Rays(padded.origin[i:i + chunk], padded.direction[i:i + chunk],
                  padded.depth[i:i + chunk], padded.scale)
        parts.append(fn(params, sl))
    out = {k: np.concatenate([np.asarray(p[k]) for p in parts])[:n] for k in parts[0]}
    return {k: v.reshape((height, width) + v.shape[1:]) for k, v in out.items()}
