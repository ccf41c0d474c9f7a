"""Train step, batcher and loop on a tiny analytic box room (one compile per stage)."""

import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from panrecon_jax.config import load_config
from panrecon_jax.data import camera
from panrecon_jax.data.scene import SceneNorm
from panrecon_jax.train import loop, step as step_mod
from panrecon_jax.train.batcher import TrainData, bilinear_features, sample_batch
from panrecon_jax.train.state import init_state, param_groups
from tests.conftest import REPO

N, H, W = 4, 24, 32
HALF = 1.5  # the room is the box [-1.5, 1.5]^3 m, seen from inside
K = np.array([[20.0, 0, 15.5], [0, 20.0, 11.5], [0, 0, 1]])


def box_room() -> tuple[TrainData, SceneNorm]:
    """Frames of a box room: analytic z-depth of the walls and a colour pattern on them."""
    c2w = np.tile(np.eye(4), (N, 1, 1))
    for i in range(N):
        a = i * np.pi / 2
        c2w[i, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        c2w[i, :3, 3] = [0.1 * i, 0.05, -0.1]
    uv = camera.pixel_grid(H, W).reshape(-1, 2)
    d_cam = camera.camera_dirs(K, uv)  # z = 1: the ray parameter is z-depth
    depth, rgb = [], []
    for i in range(N):
        d = d_cam @ c2w[i, :3, :3].T
        o = c2w[i, :3, 3]
        t = np.min((np.sign(d) * HALF - o) / np.where(np.abs(d) < 1e-9, 1e-9, d), axis=1)
        p = o + t[:, None] * d
        depth.append(t.reshape(H, W))
        rgb.append((127.5 + 127.5 * np.sin(3.0 * p)).reshape(H, W, 3))
    data = TrainData(rgb=np.stack(rgb).astype(np.uint8), depth=np.stack(depth).astype(np.float32),
                     K=np.tile(K, (N, 1, 1)), c2w=c2w, names=[f"f{i}" for i in range(N)])
    scale = HALF * 1.1
    return data, SceneNorm(np.zeros(3), scale, -np.full(3, HALF), np.full(3, HALF))


def with_labels(data: TrainData, registry) -> TrainData:
    """Walls (stuff) everywhere, a 'chair' (thing, instance 1 or 2) in a band, some unknown."""
    sem = np.full((N, H, W), registry.id_of("wall"), np.uint16)
    inst = np.zeros((N, H, W), np.uint16)
    sem[:, 8:16, 4:14] = registry.id_of("chair")
    inst[:, 8:16, 4:14] = 1
    inst[2:, 8:16, 4:14] = 2
    sem[:, :3] = 0  # unknown
    feats = np.random.default_rng(0).normal(size=(N, 2, 3, 8)).astype(np.float16)
    return data.with_labels(sem, inst, feats)


def labelled_device_data(config, room):
    """The room's frames with with_labels' maps, as stage 2's device data."""
    from panrecon_jax.config import class_registry

    registry = class_registry(config)
    data, norm = room
    return with_labels(data, registry).to_device(norm, thing_mask=registry.thing_mask(),
                                                 num_instances=32)


@pytest.fixture(scope="module")
def room():
    return box_room()


def make_config(**overrides):
    over = {"train.steps": 40, "train.log_every": 3, "train.ckpt_every": 3}
    over.update(overrides)
    return load_config(str(REPO / "configs" / "smoke.py"), over)


@pytest.fixture(scope="module")
def stage1():
    """The stage-1 step of the test config, built fresh, with the traces it took."""
    config = make_config()
    step_mod._build.cache_clear()
    before = step_mod.TRACES[1]
    fn = step_mod.make_train_step(config, stage=1)
    return config, fn, before


def fresh_state(config, stage=1):
    params = loop.initial_params(config, stage)
    return init_state(params, step_mod.optimizer_for(config, stage=stage), int(config.seed))


def test_step_traces_once_over_several_steps(stage1, room):
    config, fn, before = stage1
    data, norm = room
    dev = data.to_device(norm)
    state = fresh_state(config)
    for _ in range(4):
        state, metrics = fn(state, dev)
    assert step_mod.TRACES[1] - before == 1
    assert int(state.step) == 4 and fn._cache_size() == 1
    assert set(metrics) >= {"loss", "depth", "sdf_near", "sdf_far", "eikonal", "color"}
    assert all(isinstance(v, jax.Array) for v in metrics.values())


def test_loss_decreases_on_a_tiny_scene(stage1, room):
    config, fn, _ = stage1
    data, norm = room
    dev = data.to_device(norm)
    state = fresh_state(config)
    losses = []
    for _ in range(40):
        state, m = fn(state, dev)
        losses.append(m["loss"])
    losses = np.asarray(jax.device_get(losses))
    assert np.isfinite(losses).all()
    assert losses[-8:].mean() < 0.6 * losses[:4].mean()


def test_resume_ends_where_an_uninterrupted_run_ends(stage1, room, tmp_path):
    config, _, _ = stage1
    data, norm = room
    whole = loop.train(config, 1, data, norm, tmp_path / "a", until_step=10, progress=False)
    loop.train(config, 1, data, norm, tmp_path / "b", until_step=5, progress=False)
    assert json.loads((tmp_path / "b" / loop.META).read_text())["step"] == 5
    resumed = loop.train(config, 1, data, norm, tmp_path / "b", until_step=10, progress=False)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(resumed)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    rec = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rec] == [3, 6, 9, 10] and rec[0]["rays_per_s"] > 0
    loaded = loop.load_params(config, 1, tmp_path / "b")
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(loaded)):
        np.testing.assert_array_equal(a, b)


def test_stage1_checkpoints_of_either_optimiser_layout_resume(stage1, room, tmp_path):
    """Stage 1's Adam state has no 'frozen' group (train.stage2_frozen's), as before that key
    existed, so those checkpoints resume; the previous stop's code wrote an empty one, which
    is ignored; a group that holds arrays must be there."""
    import hashlib

    from flax import serialization

    config, _, _ = stage1
    data, norm = room
    whole = loop.train(config, 1, data, norm, tmp_path / "a", until_step=8, progress=False)

    def rewrite(edit) -> Path:
        loop.train(config, 1, data, norm, tmp_path / "b", until_step=5, progress=False)
        ckpt = max((tmp_path / "b" / loop.CKPT_DIR).glob("*.state.msgpack"))
        raw = serialization.msgpack_restore(ckpt.read_bytes())
        edit(raw["opt_state"]["inner_states"])
        blob = serialization.msgpack_serialize(raw)
        ckpt.write_bytes(blob)
        meta_path = tmp_path / "b" / loop.META
        meta = json.loads(meta_path.read_text())
        meta["sha256"][ckpt.name] = hashlib.sha256(blob).hexdigest()
        meta_path.write_text(json.dumps(meta))
        return ckpt

    assert "frozen" not in serialization.to_state_dict(fresh_state(config).opt_state)[
        "inner_states"]
    rewrite(lambda inner: inner.update(frozen={"inner_state": {}}))
    resumed = loop.train(config, 1, data, norm, tmp_path / "b", until_step=8, progress=False)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(resumed)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    shutil.rmtree(tmp_path / "b")
    ckpt = rewrite(lambda inner: inner.pop("decoder"))  # a group with arrays is not filled in
    with pytest.raises(ValueError, match=f"{ckpt.name}: checkpoint does not match"):
        loop.train(config, 1, data, norm, tmp_path / "b", until_step=8, progress=False)


def test_nan_stops_with_the_step_range_and_keeps_the_last_good_checkpoint(stage1, room,
                                                                           tmp_path):
    config, _, _ = stage1
    data, norm = room
    good = loop.train(config, 1, data, norm, tmp_path, until_step=4, progress=False)
    bad = TrainData(rgb=data.rgb, depth=data.depth, K=np.full_like(data.K, np.nan),
                    c2w=data.c2w)
    with pytest.raises(loop.NonFiniteLoss, match="between step 5 and 6"):
        loop.train(config, 1, bad, norm, tmp_path, progress=False)
    assert json.loads((tmp_path / loop.META).read_text())["step"] == 4
    kept = loop.load_params(config, 1, tmp_path)
    for a, b in zip(jax.tree.leaves(good), jax.tree.leaves(kept)):
        np.testing.assert_array_equal(a, b)


def test_stage2_trains_labels_without_bending_geometry(room):
    # geometry losses off, so any change of geometry params could only come from labels;
    # no importance samples: half the graph to compile (stage 1's test covers that path)
    config = make_config(**{f"train.weights.{k}": 0.0
                            for k in ("depth", "sdf_near", "sdf_far", "eikonal", "color")},
                         **{"field.sampling.n_importance": 0, "train.stage2_frozen": False})
    dev = labelled_device_data(config, room)
    state = fresh_state(config, stage=2)
    before = jax.device_get(state.params)
    fn = step_mod.make_train_step(config, stage=2)
    sem_losses = []
    for _ in range(12):
        state, m = fn(state, dev)
        sem_losses.append(float(m["semantic"]))
    after = jax.device_get(state.params)
    for name in ("geometry", "color"):
        np.testing.assert_array_equal(before["grid"][name], after["grid"][name])
    for a, b in zip(jax.tree.leaves(before["sdf"]), jax.tree.leaves(after["sdf"])):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(before["grid"]["semantic"], after["grid"]["semantic"])
    assert not np.array_equal(before["instance"][0]["w"], after["instance"][0]["w"])
    assert np.isfinite([float(m[k]) for k in ("semantic", "instance", "feature")]).all()
    assert sem_losses[-1] < sem_losses[0]


def test_instance_targets_follow_the_label_rules():
    is_thing = jnp.asarray([False, False, True])  # 0 void, 1 stuff, 2 thing
    sem = jnp.asarray([0, 1, 2, 2, 1])
    inst = jnp.asarray([5, 0, 3, 0, 4])
    slot, mask = step_mod.instance_targets(sem, inst, is_thing)
    np.testing.assert_array_equal(mask, [False, True, True, False, True])
    np.testing.assert_array_equal(np.asarray(slot)[np.asarray(mask)], [0, 3, 0])


def test_batcher_draws_real_pixels_of_every_frame(room):
    data, norm = room
    rays, tgt = jax.jit(sample_batch, static_argnums=2)(pixel_coded(data).to_device(norm),
                                                       jax.random.PRNGKey(0), 512)
    f, v, u = drawn_pixels(tgt)
    assert np.bincount(f, minlength=N).min() > 512 / N * 0.6
    np.testing.assert_allclose(rays.origin, (data.c2w[f, :3, 3] - norm.center) / norm.scale,
                               atol=1e-6)
    np.testing.assert_allclose(tgt["depth"], data.depth[f, v, u])
    d = np.einsum("rij,rj->ri", data.c2w[f, :3, :3],
                  camera.camera_dirs(K, np.stack([u, v], -1).astype(float))) / norm.scale
    np.testing.assert_allclose(rays.direction, d, atol=1e-5)


def pixel_coded(data: TrainData) -> TrainData:
    """data with rgb = (60 frame, 10 v, 7 u): each drawn ray says which pixel it is."""
    code = np.zeros_like(data.rgb)
    code[..., 0] = np.arange(N)[:, None, None] * 60
    code[..., 1] = np.arange(H)[None, :, None] * 10
    code[..., 2] = np.arange(W)[None, None, :] * 7
    return TrainData(rgb=code, depth=data.depth, K=data.K, c2w=data.c2w)


def drawn_pixels(tgt: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame, v, u) int [R] of pixel_coded rays."""
    rgb = np.rint(np.asarray(tgt["rgb"]) * 255).astype(int)
    return rgb[:, 0] // 60, rgb[:, 1] // 10, rgb[:, 2] // 7


def test_a_depth_share_draws_its_rays_from_the_pixels_with_depth_and_only_those(room):
    data, norm = room
    coded = pixel_coded(data)
    has_depth = np.random.default_rng(3).random(data.depth.shape) < 0.3  # LiDAR-like
    sparse = TrainData(rgb=coded.rgb, depth=np.where(has_depth, data.depth, 0.0), K=data.K,
                       c2w=data.c2w)
    draw = jax.jit(sample_batch, static_argnums=(2, 3))
    key = jax.random.PRNGKey(4)
    _, mixed = draw(sparse.to_device(norm, depth_pixels=True), key, 512, 200)
    f, v, u = drawn_pixels(mixed)
    assert has_depth[f[-200:], v[-200:], u[-200:]].all()  # the last 200: pixels with depth
    assert 0.2 < has_depth[f[:-200], v[:-200], u[:-200]].mean() < 0.4  # the rest: uniform
    flat = (f[-200:] * H + v[-200:]) * W + u[-200:]
    assert len(np.unique(flat)) > 150  # many different depth pixels, not a few repeated
    np.testing.assert_array_equal(np.asarray(mixed["depth"]), sparse.depth[f, v, u])
    # share 0 draws exactly what the uniform batcher always drew: one randint over all pixels
    _, uniform = draw(sparse.to_device(norm), key, 512, 0)
    flat = np.asarray(jax.random.randint(key, (512,), 0, N * H * W, dtype=jnp.int32))
    expect = (flat // (H * W), flat % (H * W) // W, flat % W)
    np.testing.assert_array_equal(np.stack(drawn_pixels(uniform)), np.stack(expect))
    # the step's count comes from the config: batch_rays x depth_ray_share, rounded
    spec = step_mod.StepSpec.from_config(make_config(**{"train.depth_ray_share": 0.3}), 1)
    assert spec.depth_rays == round(spec.batch_rays * 0.3) > 0
    empty = TrainData(rgb=data.rgb, depth=np.zeros_like(data.depth), K=data.K, c2w=data.c2w)
    with pytest.raises(ValueError, match="needs pixels with depth"):
        draw(empty.to_device(norm, depth_pixels=True), key, 512, 200)


def test_a_depth_share_without_depth_is_refused_before_training(room, tmp_path):
    data, norm = room
    empty = TrainData(rgb=data.rgb, depth=np.zeros_like(data.depth), K=data.K, c2w=data.c2w)
    with pytest.raises(ValueError, match="depth_ray_share=0.5 draws rays from the pixels"):
        loop.train(make_config(**{"train.depth_ray_share": 0.5}), 1, empty, norm,
                   tmp_path / "s1", progress=False)
    assert not list(tmp_path.glob("s1/ckpt/*"))  # nothing was trained


def test_bilinear_features_align_pixel_centres():
    h, w = 3, 4
    fmap = np.zeros((1, h, w, 2), np.float32)
    fmap[0, :, :, 0] = np.arange(w)[None, :]  # feature 0 = low-res column
    fmap[0, :, :, 1] = np.arange(h)[:, None]
    u = jnp.asarray([0.0, 15.5, 31.0, 7.5])
    v = jnp.asarray([0.0, 11.5, 23.0, 5.5])
    out = np.asarray(bilinear_features(jnp.asarray(fmap), jnp.zeros(4, jnp.int32), u, v, 24, 32))
    expect_x = np.clip((np.asarray(u) + 0.5) * w / 32 - 0.5, 0, w - 1)
    expect_y = np.clip((np.asarray(v) + 0.5) * h / 24 - 0.5, 0, h - 1)
    np.testing.assert_allclose(out, np.stack([expect_x, expect_y], -1), atol=1e-6)


def test_param_groups_split_grids_decoders_and_temperature(room):
    params = loop.initial_params(make_config(), 1)
    groups = param_groups(params)
    assert set(jax.tree.leaves(groups["grid"]["color"])) == {"grid"}
    assert set(jax.tree.leaves(groups["grid"]["geometry"])) == {"geometry_grid"}
    assert set(jax.tree.leaves(groups["sdf"])) == {"geometry_decoder"}
    assert set(jax.tree.leaves(groups["color"])) == {"decoder"}
    assert jax.tree.leaves(groups["xi"]) == ["xi"]


def test_geometry_lr_scale_slows_only_the_geometry(room):
    """One Adam step moves every leaf by ~lr: geometry leaves by geometry_lr_scale * lr."""
    data, norm = room

    def first_step_change(scale):
        config = make_config(**{"train.geometry_lr_scale": scale})
        state = fresh_state(config)
        before = jax.tree.map(np.array, state.params)
        after, _ = step_mod.make_train_step(config, stage=1)(state, data.to_device(norm))
        return jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - b).max()),
                            after.params, before)

    full, slow = first_step_change(1.0), first_step_change(0.1)
    for path in (("grid", "geometry"), ("sdf", 0, "w")):
        a, b = full[path[0]][path[1]], slow[path[0]][path[1]]
        if len(path) == 3:
            a, b = a[path[2]], b[path[2]]
        np.testing.assert_allclose(b, 0.1 * a, rtol=0.05)
    np.testing.assert_allclose(slow["grid"]["color"], full["grid"]["color"], rtol=1e-3)
    np.testing.assert_allclose(slow["color"][0]["w"], full["color"][0]["w"], rtol=1e-3)
    with pytest.raises(ValueError, match="geometry_lr_scale"):
        fresh_state(make_config(**{"train.geometry_lr_scale": 0.0}))


def test_bad_train_data_is_a_clear_error(room):
    data, norm = room
    with pytest.raises(ValueError, match="TrainData.depth must be"):
        TrainData(rgb=data.rgb, depth=data.depth[:, :5], K=data.K, c2w=data.c2w)
    with pytest.raises(ValueError, match="TrainData.rgb must be uint8"):
        TrainData(rgb=data.rgb.astype(np.float32), depth=data.depth, K=data.K, c2w=data.c2w)
    from panrecon_jax.config import class_registry
    registry = class_registry(make_config())
    labelled = with_labels(data, registry)
    with pytest.raises(ValueError, match="instance slots"):
        labelled.to_device(norm, thing_mask=registry.thing_mask(), num_instances=2)


def test_a_checkpoint_of_another_grid_size_is_refused_by_name(tmp_path):
    """from_bytes keeps the saved shapes: the loader must notice a changed config."""
    config = make_config()
    loop.save_checkpoint(tmp_path, fresh_state(config))
    other = make_config(**{"field.geometry.log2_table": 11})
    with pytest.raises(ValueError, match=r"state\.msgpack.*shapes differ.*geometry"):
        loop.load_params(other, 1, tmp_path)
    assert loop.load_params(config, 1, tmp_path) is not None


@pytest.mark.parametrize("init, expect", [("stage1", 0.1), ("scratch", 1.0)])
def test_stage2_continues_stage1_geometry_at_a_lower_rate(init, expect):
    """A first Adam step moves each leaf by its rate: stage 2 from stage 1 moves the geometry
    by stage2_geometry_lr_scale x lr, the fresh label table by the full lr."""
    config = make_config(**{"train.stage2_init": init, "train.stage2_geometry_lr_scale": 0.1,
                            "train.stage2_frozen": False})
    params = loop.initial_params(config, 2)
    tx = step_mod.optimizer_for(config, stage=2)
    grads = jax.tree.map(jnp.ones_like, params)
    updates, _ = tx.update(grads, tx.init(params), params)
    lr = float(config.train.lr_grid)
    np.testing.assert_allclose(np.abs(updates["grid"]["geometry"]).max(), expect * lr, rtol=1e-4)
    np.testing.assert_allclose(np.abs(updates["grid"]["semantic"]).max(), lr, rtol=1e-4)
    np.testing.assert_allclose(np.abs(updates["sdf"][0]["w"]).max(),
                               expect * float(config.train.lr_decoder), rtol=1e-4)
    s1 = step_mod.optimizer_for(config, stage=1)  # stage 1 is never slowed
    u1, _ = s1.update(jax.tree.map(jnp.ones_like, loop.initial_params(config, 1)),
                      s1.init(loop.initial_params(config, 1)))
    np.testing.assert_allclose(np.abs(u1["grid"]["geometry"]).max(), lr, rtol=1e-4)


def test_params_load_from_a_checkpoint_with_another_optimiser_layout(tmp_path):
    """Export and eval need only the field: a checkpoint written under other optimiser
    groups (an older version) still gives its params, while resuming it is refused."""
    config = make_config()
    state = fresh_state(config)
    params = jax.tree.map(lambda a: np.asarray(a) + 0.5, jax.device_get(state.params))
    old = state._replace(params=params, opt_state={"grid": np.zeros(3), "xi": np.zeros(1)})
    loop.save_checkpoint(tmp_path, old)
    got = loop.load_params(config, 1, tmp_path)
    jax.tree.map(np.testing.assert_array_equal, got, params)
    with pytest.raises(ValueError, match=r"state\.msgpack"):
        loop.load_checkpoint(tmp_path, fresh_state(config))


def test_stage2_frozen_trains_only_the_labels_with_the_full_steps_label_losses(room):
    """train.stage2_frozen: geometry, colour and temperature stay bit-identical even with the
    geometry losses on; the label losses of its first step are the full step's (same rays,
    same detached weights); later steps lower them."""
    config = make_config(**{"train.stage2_frozen": True})
    full_config = make_config(**{"train.stage2_frozen": False})
    dev = labelled_device_data(config, room)
    state = fresh_state(config, stage=2)
    before = jax.device_get(state.params)
    _, full = step_mod.make_train_step(full_config, stage=2)(fresh_state(full_config, 2), dev)
    fn = step_mod.make_train_step(config, stage=2)
    metrics = []
    for _ in range(12):
        state, m = fn(state, dev)
        metrics.append(jax.device_get(m))
    assert set(metrics[0]) == {"loss", "semantic", "instance", "feature", "inv_s"}
    for k in ("semantic", "instance", "feature"):
        np.testing.assert_allclose(metrics[0][k], float(full[k]), rtol=1e-5, err_msg=k)
    after = jax.device_get(state.params)
    for name in ("sdf", "color", "xi"):
        for a, b in zip(jax.tree.leaves(before[name]), jax.tree.leaves(after[name])):
            np.testing.assert_array_equal(a, b)
    for name in ("geometry", "color"):
        np.testing.assert_array_equal(before["grid"][name], after["grid"][name])
    assert not np.array_equal(before["grid"]["semantic"], after["grid"]["semantic"])
    assert not np.array_equal(before["instance"][0]["w"], after["instance"][0]["w"])
    assert metrics[-1]["semantic"] < metrics[0]["semantic"]
    # no Adam moments are kept for the frozen branches
    frozen_state = [x for x in jax.tree.leaves(state.opt_state)
                    if x.shape == before["grid"]["geometry"].shape]
    assert not frozen_state


def test_class_balance_weights_the_semantic_loss_from_the_frames_label_counts(room):
    """train.semantic_class_balance: the device data carries class_weight from all frames'
    label pixels (the rare chair above the walls), the same rays' semantic loss changes, and
    the step still trains; at 0 there are no weights (the paper's unweighted loss)."""
    from panrecon_jax.config import class_registry
    from panrecon_jax.field.losses import class_weights

    config = make_config(**{"train.stage2_frozen": True})
    balanced = make_config(**{"train.stage2_frozen": True, "train.semantic_class_balance": 1.0})
    registry = class_registry(config)
    data, norm = room
    labelled = with_labels(data, registry)
    thing = registry.thing_mask()
    off = labelled.host_arrays(norm, thing_mask=thing, class_balance=(0.0, 10.0))
    assert off.class_weight is None
    host = labelled.host_arrays(norm, thing_mask=thing, class_balance=(1.0, 10.0))
    counts = np.bincount(labelled.semantic.reshape(-1), minlength=thing.shape[0])
    np.testing.assert_allclose(host.class_weight,
                               class_weights(counts, power=1.0, max_weight=10.0))
    chair, wall = registry.id_of("chair"), registry.id_of("wall")
    assert host.class_weight[chair] > 1.0 > host.class_weight[wall] > 0
    dev = jax.tree.map(jnp.asarray, host)
    plain_dev = labelled_device_data(config, room)
    _, plain = step_mod.make_train_step(config, stage=2)(fresh_state(config, 2), plain_dev)
    fn = step_mod.make_train_step(balanced, stage=2)
    state = fresh_state(balanced, 2)
    sem = []
    for _ in range(12):
        state, m = fn(state, dev)
        sem.append(float(m["semantic"]))
    assert abs(sem[0] - float(plain["semantic"])) > 1e-4  # same rays, other weights
    assert np.isfinite(sem).all() and sem[-1] < sem[0]


@pytest.mark.parametrize("key, value, expect", [
    ("train.stage2_init", "scratch", "stage2_frozen=True keeps stage 1's geometry"),
    ("train.semantic_class_balance", -0.5, "expected a power >= 0"),
    ("train.semantic_class_weight_max", 0.5, "semantic_class_weight_max=0.5: expected >= 1"),
    ("train.device_frames_gib", -1.0, "device_frames_gib=-1.0: expected >= 0 GiB"),
    ("train.depth_ray_share", 1.0, "depth_ray_share=1.0: expected a share of each batch"),
])
def test_train_keys_that_cannot_work_are_reported_before_any_stage(key, value, expect):
    from panrecon_jax.validate import config_problems

    config = make_config(**{"train.stage2_frozen": True})
    assert not [p for p in config_problems(config)
                if "stage2_frozen" in p or "frames_gib" in p or "depth_ray_share" in p]
    problems = config_problems(make_config(**{"train.stage2_frozen": True, key: value}))
    assert any(expect in p for p in problems), problems


def test_the_distortion_loss_is_computed_only_when_weighted(room):
    """train.weights.distortion = 0 (the default) adds no term; > 0 adds a finite one."""
    data, norm = room
    dev = data.to_device(norm)
    off = make_config()
    on = make_config(**{"train.weights.distortion": 0.5})
    _, m_off = step_mod.make_train_step(off, stage=1)(fresh_state(off), dev)
    _, m_on = step_mod.make_train_step(on, stage=1)(fresh_state(on), dev)
    assert "distortion" not in m_off
    assert np.isfinite(float(m_on["distortion"])) and float(m_on["distortion"]) > 0
    assert float(m_on["loss"]) > float(m_off["loss"])  # the same rays, one term more
