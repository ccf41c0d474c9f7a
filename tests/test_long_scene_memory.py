"""Long scenes in bounded memory: lazy labels through association, memory-mapped training
frames, and the host batcher that reads only the drawn pixels (same batch as on device)."""

from __future__ import annotations

import dataclasses
import time
from types import SimpleNamespace

import jax
import numpy as np
import pytest

import assoc_scenes as sc
from panrecon_jax import stages
from panrecon_jax.association import associate, load_association, save_association
from panrecon_jax.config import load_config
from panrecon_jax.data.scene import SceneNorm
from panrecon_jax.streaming import LazySequence, threaded_map
from panrecon_jax.perception.stage import load_perception, run_perception
from panrecon_jax.train.batcher import sample_batch, sample_batch_host
from perception_toy import CONFIGS, toy_config, toy_scene


def test_lazy_sequence_reads_on_access_keeps_one_item():
    reads = []
    seq = LazySequence(4, lambda i: reads.append(i) or i * 10)
    assert len(seq) == 4 and seq[1] == 10 and seq[1] == 10 and reads == [1]
    assert seq[-1] == 30 and seq[1:3] == [10, 20] and list(seq) == [0, 10, 20, 30]
    with pytest.raises(IndexError):
        seq[4]
    pair = LazySequence(2, lambda i: reads.append(i) or (i, -i))
    reads.clear()
    first, second = pair.map(lambda p: p[0]), pair.map(lambda p: p[1])
    assert (first[1], second[1]) == (1, -1) and reads == [1]  # one computation, two views


@pytest.mark.parametrize("method", ["graph", "tracking"])
def test_association_of_lazy_frames_equals_lists(tmp_path, method):
    cfg = load_config(str(CONFIGS / "smoke.py")).association
    cfg.method = method
    mesh, K, c2w, depth, _, labels = sc.chair_beside_table(6)
    eager = associate(mesh, K, c2w, depth, labels, sc.CLASSES, cfg)
    reads = []
    lazy_labels = LazySequence(len(labels), lambda f: reads.append(f) or labels[f])
    lazy_depth = LazySequence(len(depth), lambda f: depth[f])
    lazy = associate(mesh, K, c2w, lazy_depth, lazy_labels, sc.CLASSES, cfg)
    assert reads  # frames were read through the sequence, never copied into a list
    for name in ("vertex_instance", "vertex_class", "instance_class"):
        np.testing.assert_array_equal(getattr(lazy, name), getattr(eager, name))
    save_association(lazy, tmp_path)
    back = load_association(tmp_path)
    assert isinstance(back.associated, LazySequence) and len(back.associated) == len(labels)
    for a, b, ia, ib in zip(back.associated, eager.associated, back.instance_ignore,
                            eager.instance_ignore):
        for field in ("semantic", "instance", "instance_score"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
        np.testing.assert_array_equal(ia, ib)


def test_lazy_perception_load_equals_eager(tmp_path):
    config = toy_config()
    scene = toy_scene(config)
    run_perception(scene, config, tmp_path)
    labels, feats = load_perception(tmp_path)
    lazy_labels, lazy_feats = load_perception(tmp_path, lazy=True)
    assert isinstance(lazy_labels, LazySequence) and isinstance(lazy_feats, np.memmap)
    np.testing.assert_array_equal(np.asarray(lazy_feats), feats)
    for a, b in zip(lazy_labels, labels):
        np.testing.assert_array_equal(a.semantic, b.semantic)
        np.testing.assert_array_equal(a.instance, b.instance)
    _, sub = load_perception(tmp_path, scene.names[::-1], lazy=True)  # another order: a copy
    np.testing.assert_array_equal(sub, feats[::-1])


def test_memory_mapped_frames_and_host_batches_equal_the_device_path(tmp_path):
    config = toy_config()
    scene = toy_scene(config)
    n, h, w = scene.depth.shape
    rng = np.random.default_rng(0)
    sem = rng.integers(0, 4, (n, h, w)).astype(np.uint16)
    ins = rng.integers(0, 3, (n, h, w)).astype(np.uint16)
    feats = rng.normal(size=(n, 9, 12, 8)).astype(np.float16)
    np.save(tmp_path / "features.npy", feats)
    labels = (LazySequence(n, sem.__getitem__), LazySequence(n, ins.__getitem__))
    # stage 2's training data as stages.py builds it: in memory, or streamed to the host
    in_memory = stages._train_data(SimpleNamespace(config=config), scene, tmp_path / "unused",
                                   labels, feats)
    host_config = toy_config({"train.device_frames_gib": 0.0})
    mapped = stages._train_data(SimpleNamespace(config=host_config), scene,
                                tmp_path / "cache", labels,
                                np.load(tmp_path / "features.npy", mmap_mode="r"))
    assert not isinstance(in_memory.rgb, np.memmap) and not (tmp_path / "unused").exists()
    for name in ("rgb", "depth", "semantic", "instance", "features"):
        assert isinstance(getattr(mapped, name), np.memmap), name
    for name in ("rgb", "depth", "semantic", "instance", "features"):
        np.testing.assert_array_equal(np.asarray(getattr(mapped, name)),
                                      getattr(in_memory, name))
    norm = SceneNorm(np.array([0.1, -0.2, 1.0]), 2.5, np.full(3, -2.0), np.full(3, 2.0))
    thing = np.array([False, False, True, True])
    device = in_memory.to_device(norm, thing_mask=thing)
    draw = jax.jit(sample_batch, static_argnums=2)
    for step in range(3):
        key = jax.random.fold_in(jax.random.PRNGKey(0), step)
        rays, tgt = draw(device, key, 512)
        host_rays, host_tgt = sample_batch_host(mapped, norm, key, 512)
        assert set(tgt) == set(host_tgt) == {"rgb", "depth", "frame", "semantic", "instance",
                                             "feature"}
        for k in tgt:
            if k == "feature":  # bilinear weights: the jitted path may fuse multiply-adds
                # (a 2-vCPU Xeon differed in the last bit of 27 % of the values)
                np.testing.assert_allclose(np.asarray(host_tgt[k]), np.asarray(tgt[k]),
                                           rtol=1e-6, atol=1e-6, err_msg=k)
                continue
            np.testing.assert_array_equal(np.asarray(host_tgt[k]), np.asarray(tgt[k]), k)
        for a, b in zip(host_rays, rays):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # with a share of the rays drawn from the pixels with depth: the same batch again
    device = in_memory.to_device(norm, thing_mask=thing, depth_pixels=True)
    for step in range(2):
        key = jax.random.fold_in(jax.random.PRNGKey(1), step)
        rays, tgt = jax.jit(sample_batch, static_argnums=(2, 3))(device, key, 512, 128)
        host_rays, host_tgt = sample_batch_host(mapped, norm, key, 512, 128)
        assert (np.asarray(tgt["depth"])[-128:] > 0).all()
        for k in tgt:
            if k == "feature":  # bilinear weights: the jitted path may fuse multiply-adds
                # (a 2-vCPU Xeon differed in the last bit of 27 % of the values)
                np.testing.assert_allclose(np.asarray(host_tgt[k]), np.asarray(tgt[k]),
                                           rtol=1e-6, atol=1e-6, err_msg=k)
                continue
            np.testing.assert_array_equal(np.asarray(host_tgt[k]), np.asarray(tgt[k]), k)
        for a, b in zip(host_rays, rays):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_frames_max_of_a_memory_mapped_stack_reads_it_in_blocks(tmp_path):
    from panrecon_jax.streaming import frames_max

    stack = np.random.default_rng(1).integers(0, 500, (7, 5, 4)).astype(np.uint16)
    stack[5, 2, 3] = 999
    np.save(tmp_path / "labels.npy", stack)
    mapped = np.load(tmp_path / "labels.npy", mmap_mode="r")
    assert frames_max(mapped, block=2) == frames_max(stack) == 999
    assert frames_max(mapped[:, 1], block=3) == int(stack[:, 1].max())  # a view of the map
    assert frames_max(np.zeros((0, 3), np.uint16)) == 0


def test_threaded_map_keeps_order_bounds_lookahead_and_raises_at_the_item():
    started = []

    def fn(i):
        started.append(i)
        if i == 7:
            raise ValueError("frame 7 is bad")
        time.sleep(0.002 * (i % 3))  # items finish out of order
        return i * i

    out = threaded_map(fn, 12, workers=2)
    for k in range(7):
        assert next(out) == k * k
        time.sleep(0.05)  # a slow reader: an unbounded map would start every item by now
        assert max(started) == min(k + 2 * 2, 11)  # exactly two items a worker ahead
    with pytest.raises(ValueError, match="frame 7"):
        next(out)
    assert list(threaded_map(lambda i: -i, 5, workers=1)) == [0, -1, -2, -3, -4]
    assert list(threaded_map(lambda i: i, 0)) == []


def test_threaded_map_reader_stopping_early_cancels_the_rest():
    started = []
    out = threaded_map(lambda i: started.append(i) or time.sleep(0.01), 100, workers=2)
    next(out)
    out.close()  # the reader stops: the queued items not yet started never run
    time.sleep(0.1)
    assert len(started) <= 1 + 2 * 2


def test_observe_on_threads_equals_one_frame_at_a_time(monkeypatch):
    from panrecon_jax.association import graph, superfaces, visibility
    from panrecon_jax.streaming import threaded_map as pooled

    mesh, K, c2w, depth, _, labels = sc.chair_beside_table(6)
    vertices, faces = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
    edges = superfaces.mesh_edges(faces, len(vertices))
    segment = superfaces.felzenszwalb_segments(
        len(vertices), edges, superfaces.edge_weights(vertices, mesh.vertex_normals, edges),
        k=0.05, min_size=20)
    spacing = visibility.vertex_spacing(vertices, edges)
    rendered = depth + 0.01  # a hole-depth stack beside the sensor's
    thing = sc.CLASSES.thing_mask()

    def observed(workers, band=1.0):
        monkeypatch.setattr(graph, "threaded_map",
                            lambda fn, n: pooled(fn, n, workers=workers))
        lazy = LazySequence(len(labels), lambda f: labels[f])  # read on the threads
        return graph.observe(segment, vertices, spacing, K, c2w, depth, lazy, thing,
                             tol=0.05, rendered_depth=rendered, mask_band_cells=band)

    threaded, serial = observed(2), observed(1)
    assert threaded.hit_mask.size and threaded.mask_frame.size > len(labels)
    for field in dataclasses.fields(serial):
        a, b = getattr(threaded, field.name), getattr(serial, field.name)
        assert np.asarray(a).dtype == np.asarray(b).dtype, field.name
        np.testing.assert_array_equal(a, b, err_msg=field.name)
    # each hit is of a mask of a frame that saw that superface, at most the mask's pixels
    # (masks not grown): a hit credited to another frame's mask fails one or the other
    obs = observed(2, band=0.0)
    seen = set(zip(obs.vis_frame.tolist(), obs.vis_node.tolist()))
    assert all((int(obs.mask_frame[q]), int(n)) in seen
               for q, n in zip(obs.hit_mask, obs.hit_node))
    area = np.array([(labels[f].instance == m).sum()
                     for f, m in zip(obs.mask_frame, obs.mask_local)])
    assert np.all(np.bincount(obs.hit_mask, weights=obs.hit_count, minlength=len(area)) <= area)


def test_lazy_train_data_reads_a_frame_only_when_used():
    """TrainData.from_scene(lazy=True) keeps a loader's LazyFrames lazy (a multi-host run
    reads only its own frames): nothing read until a frame is, depth cleaned on the read,
    every frame and the draws' depth-pixel index equal to the eager TrainData's."""
    from panrecon_jax.data.scene import LazyFrames
    from panrecon_jax.train.batcher import TrainData

    scene = toy_scene(toy_config())
    n = scene.num_frames
    depth = np.array(scene.depth, np.float32)
    depth[1, :2] = np.nan  # a sensor's invalid returns: cleaned to 0 either way
    depth[2, 3:5] = -1.0
    read = []

    def lazy(stack):
        def reader(path):
            read.append(int(path.name))
            return stack[int(path.name)]
        return LazyFrames([str(i) for i in range(n)], reader, stack.shape[1:], stack.dtype)

    lazy_scene = dataclasses.replace(scene, rgb=lazy(np.asarray(scene.rgb)), depth=lazy(depth),
                                     validate=False)
    data = TrainData.from_scene(lazy_scene, [2, 0, 1], lazy=True)
    assert not read and isinstance(data.rgb, LazyFrames) and isinstance(data.depth, LazyFrames)
    eager = TrainData.from_scene(dataclasses.replace(scene, depth=depth, validate=False),
                                 [2, 0, 1])
    assert data.frame_gib == pytest.approx(eager.frame_gib)
    np.testing.assert_array_equal(data.rgb[1:3], eager.rgb[1:3])
    assert sorted(read) == [0, 1]  # frames 1 and 2 of the selection only
    np.testing.assert_array_equal(np.asarray(data.depth), eager.depth)
    assert np.isfinite(eager.depth).all() and (eager.depth >= 0).all()
    np.testing.assert_array_equal(data.depth_pixels(), eager.depth_pixels())


def test_a_multi_host_stage_twos_frames_and_labels_stay_lazy(tmp_path):
    """stages._train_data with train.distributed: no frame or label read until a process
    reads its own block (train/distributed.py places them)."""
    from panrecon_jax.data.scene import LazyFrames

    config = toy_config()
    config.train.distributed = True
    scene = toy_scene(config)
    n, h, w = scene.depth.shape
    read = []

    def label_map(kind, f):
        read.append((kind, f))
        return np.full((h, w), f % 3 if kind == "semantic" else f, np.uint16)

    maps = tuple(LazySequence(n, lambda f, k=k: label_map(k, f)) for k in ("semantic", "instance"))
    data = stages._train_data(SimpleNamespace(config=config), scene, tmp_path, maps, None)
    assert not read and isinstance(data.semantic, LazyFrames)
    np.testing.assert_array_equal(data.instance[1:3], [np.full((h, w), 1), np.full((h, w), 2)])
    assert read == [("instance", 1), ("instance", 2)]  # only the maps asked for are decoded
    np.testing.assert_array_equal(data.semantic[2], np.full((h, w), 2))
    assert read[2:] == [("semantic", 2)]
    with pytest.raises(ValueError, match="semantic, instance"):  # one sequence of stacks
        stages._train_data(SimpleNamespace(config=config), scene, tmp_path,
                           LazySequence(n, lambda f: np.zeros((2, h, w), np.uint16)), None)
    np.testing.assert_array_equal(np.asarray(data.rgb), np.asarray(scene.rgb))
