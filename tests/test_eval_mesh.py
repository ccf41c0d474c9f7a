"""Mesh geometry metrics (culling, self/shifted copies) and per-vertex 3D label metrics."""

import numpy as np
import pytest
import trimesh

from conftest import REDKITCHEN
from panrecon_jax.evaluation.labels3d import mesh_label_metrics
from panrecon_jax.evaluation.mesh import mesh_metrics, observed_mask, surface_distance

# one camera at the origin looking down +z, 128x128 px, sees |x|, |y| < 0.64 z
K = np.array([[[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]]])
C2W = np.eye(4)[None]
DEPTH = np.full((1, 128, 128), 2.0, np.float32)  # a wall at z = 2 m


def plane(z, x0=0.0, size=1.0):
    m = trimesh.creation.box(extents=(size, size, 1e-9))
    m.apply_translation([x0, 0, z])
    return m


def test_mesh_against_itself_is_zero_and_against_a_shifted_copy_is_the_shift():
    kw = dict(K=K, c2w=C2W, depth=DEPTH, n_samples=40_000, seed=3)
    same = mesh_metrics(plane(2.0), plane(2.0), **kw)
    assert same["chamfer_l1_cm"] < 1e-6 and same["fscore_5cm"] == 1.0
    shifted = mesh_metrics(plane(1.98), plane(2.0), **kw)  # 2 cm towards the camera
    for key in ("acc_cm", "comp_cm", "chamfer_l1_cm"):
        assert shifted[key] == pytest.approx(2.0, abs=0.05)
    assert shifted["fscore_5cm"] == 1.0
    far = mesh_metrics(plane(1.94), plane(2.0), **kw)  # 6 cm: beyond the 5 cm threshold
    assert far["fscore_5cm"] == 0.0 and far["precision"] == 0.0


def test_scores_do_not_depend_on_the_sample_spacing():
    """Each sample's distance is to the other surface: a perfect mesh of its own
    triangulation (so other samples) scores 0 at any sample count; distances between the
    two sample sets were the samples' spacing (about 3 cm at 500 points on 1.44 m^2)."""
    gt = plane(2.0, size=1.2)  # the camera sees |x|, |y| < 1.28 at z = 2
    pred = gt.subdivide().subdivide()  # the same surface, other triangles, other samples
    kw = dict(K=K, c2w=C2W, depth=DEPTH, seed=1)
    for n in (500, 20_000):
        m = mesh_metrics(pred, gt, n_samples=n, **kw)
        assert m["chamfer_l1_cm"] < 1e-6 and m["fscore_5cm"] == 1.0
    pts = trimesh.sample.sample_surface(pred, 500, seed=7)[0]
    gap = np.min(np.linalg.norm(pts[:, None] - trimesh.sample.sample_surface(
        gt, 500, seed=1)[0][None], axis=2), axis=1)
    assert gap.mean() > 0.01  # what the sample-to-sample distance would have counted


def test_surface_distance_is_the_exact_point_to_triangle_distance():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(300, 3)) * 0.7
    tri = np.asarray(sphere.triangles)
    brute = np.stack([np.linalg.norm(trimesh.triangles.closest_point(
        tri, np.repeat(p[None], len(tri), 0)) - p, axis=1).min() for p in pts])
    np.testing.assert_allclose(surface_distance(pts, sphere, candidates=16), brute, atol=1e-9)
    shifted = plane(2.03)
    d = surface_distance(trimesh.sample.sample_surface(shifted, 200, seed=0)[0], plane(2.0))
    np.testing.assert_allclose(d, 0.03, atol=1e-9)


def test_culling_drops_occluded_and_out_of_view_geometry():
    visible, occluded, aside = plane(2.0), plane(3.0), plane(2.0, x0=4.0)
    gt = trimesh.util.concatenate([visible, occluded, aside])
    kw = dict(K=K, c2w=C2W, depth=DEPTH, n_samples=30_000, seed=0)
    culled = mesh_metrics(visible, gt, **kw)
    assert culled["comp_cm"] < 0.5 and culled["recall"] == 1.0
    assert culled["num_gt_points"] == pytest.approx(10_000, rel=0.05)
    raw = mesh_metrics(visible, gt, cull=False, **kw)
    assert raw["comp_cm"] > 50 and raw["recall"] < 0.4
    pts = np.array([[0, 0, 2.0], [0, 0, 2.04], [0, 0, 2.2], [0, 0, -1.0], [3.0, 0, 2.0]])
    np.testing.assert_array_equal(observed_mask(pts, K=K, c2w=C2W, depth=DEPTH),
                                  [True, True, False, False, False])
    as_callable = observed_mask(pts, K=K, c2w=C2W, depth=lambda i: DEPTH[i])
    assert as_callable.tolist() == [True, True, False, False, False]
    no_depth = observed_mask(pts, K=K, c2w=C2W, depth=np.zeros_like(DEPTH))
    assert not no_depth.any()


def test_observed_mask_on_threads_is_the_one_thread_mask():
    """Runs of frames on threads, ORed: the same mask as one frame after another, with and
    without normals; a bad frame's error still names it."""
    rng = np.random.default_rng(5)
    n = 7
    yaw = rng.uniform(-0.6, 0.6, n)
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, 0, 0], c2w[:, 0, 2], c2w[:, 2, 0], c2w[:, 2, 2] = (np.cos(yaw), np.sin(yaw),
                                                              -np.sin(yaw), np.cos(yaw))
    c2w[:, 0, 3] = rng.uniform(-1, 1, n)
    depth = rng.uniform(1.0, 4.0, (n, 128, 128)).astype(np.float32)
    depth[2] = 0.0  # a frame without depth sees nothing
    pts = rng.uniform([-3, -1, 0.5], [3, 1, 4.5], (5000, 3))
    normals = rng.normal(size=pts.shape)
    normals[::7] = 0.0  # seen from either side
    kw = dict(K=np.repeat(K, n, 0), c2w=c2w, depth=depth)
    for nrm in (None, normals):
        one = observed_mask(pts, normals=nrm, **kw)
        assert 0.05 < one.mean() < 0.95  # the check is not vacuous
        for workers in (2, 3, 16):
            np.testing.assert_array_equal(observed_mask(pts, normals=nrm, workers=workers,
                                                        **kw), one)
    bad = list(depth)
    bad[5] = depth[5][0]
    with pytest.raises(ValueError, match="depth of frame 5"):
        observed_mask(pts, depth=lambda i: bad[i], K=kw["K"], c2w=c2w, workers=2)


def test_mesh_metrics_errors_name_the_input():
    with pytest.raises(ValueError, match="pred_mesh"):
        mesh_metrics(trimesh.Trimesh(), plane(2.0), K=K, c2w=C2W, depth=DEPTH, n_samples=10)
    with pytest.raises(ValueError, match="after culling"):
        mesh_metrics(plane(5.0, x0=9.0), plane(2.0), K=K, c2w=C2W, depth=DEPTH, n_samples=100)


THING = np.array([False, True, True])  # 1 floor (stuff), 2 chair (thing)


def labelled_sphere(subdivisions):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = m.vertices
    sem = np.where(v[:, 2] > 0, 2, 1)
    inst = np.where(sem == 2, np.where(v[:, 0] > 0, 1, 2), 0)
    m.vertex_attributes["semantic"] = sem
    m.vertex_attributes["instance"] = inst
    return m, sem, inst


def test_mesh_labels_perfect_merged_and_resampled():
    gt, sem, inst = labelled_sphere(3)
    perfect = mesh_label_metrics(gt, sem, np.where(inst > 0, inst + 10, 0), gt,
                                 num_classes=2, thing_mask=THING)
    for k in ("mesh_miou", "mesh_mcov", "mesh_pq", "mesh_miou_on_pred", "mesh_mcov_on_pred"):
        assert perfect[k] == 1.0, k
    merged = mesh_label_metrics(gt, sem, np.where(inst > 0, 5, 0), gt, num_classes=2,
                                thing_mask=THING)
    n1, n2 = (inst == 1).sum(), (inst == 2).sum()
    assert merged["mesh_mcov"] == pytest.approx((n1 + n2) / (2 * (n1 + n2)))
    assert merged["mesh_miou"] == 1.0
    pred, psem, pinst = labelled_sphere(4)  # another tessellation of the same labelled sphere
    out = mesh_label_metrics(pred, psem, pinst, gt, num_classes=2, thing_mask=THING)
    assert out["mesh_miou"] > 0.95 and out["mesh_mcov"] > 0.9 and out["mesh_miou_on_pred"] > 0.95
    assert out["transfer"] == "nearest vertex"


def test_mesh_labels_max_distance_turns_far_vertices_into_misses():
    gt, sem, inst = labelled_sphere(3)
    top = gt.vertices[:, 2] > 0
    pred = trimesh.Trimesh(gt.vertices[top], np.zeros((0, 3), int), process=False)
    loose = mesh_label_metrics(pred, sem[top], inst[top], gt, num_classes=2, thing_mask=THING)
    strict = mesh_label_metrics(pred, sem[top], inst[top], gt, num_classes=2, thing_mask=THING,
                                max_dist_m=0.05)
    # without the limit the lower half borrows chair labels; with it, floor is missed
    assert strict["mesh_miou"] == pytest.approx(0.5)
    assert loose["mesh_miou"] < 1.0
    with pytest.raises(ValueError, match="vertex_attributes lacks"):
        mesh_label_metrics(pred, sem[top], inst[top], trimesh.creation.icosphere(1),
                           num_classes=2, thing_mask=THING)


@pytest.mark.skipif(not REDKITCHEN.is_dir(), reason="redkitchen-50 absent")
def test_real_frame_sees_its_own_depth_points_but_not_points_behind_them():
    from panrecon_jax.data import camera
    from panrecon_jax.data.sevenscenes import load_sevenscenes

    scene = load_sevenscenes(REDKITCHEN, max_frames=2)
    depth = np.asarray(scene.depth[0], np.float32)
    pts = camera.backproject(depth, scene.K[0], scene.c2w[0], stride=8)
    kw = dict(K=scene.K[:1], c2w=scene.c2w[:1], depth=depth[None], margin_m=0.05)
    assert len(pts) > 1000 and observed_mask(pts, **kw).all()
    eye = scene.c2w[0, :3, 3]
    ray = (pts - eye) / np.linalg.norm(pts - eye, axis=1, keepdims=True)
    assert not observed_mask(pts + 0.2 * ray, **kw).any()  # 20 cm behind the observed surface


def test_mesh_mcov_is_standard_an_instance_spilling_onto_stuff_pays_for_it():
    gt, sem, inst = labelled_sphere(3)
    spill = inst.copy()
    stuff = np.flatnonzero(inst == 0)
    spill[stuff[: len(stuff) // 2]] = 1  # instance 1 also covers half of the stuff vertices
    out = mesh_label_metrics(gt, sem, spill, gt, num_classes=2, thing_mask=THING)
    n1, n_spill = (inst == 1).sum(), len(stuff) // 2
    iou1 = n1 / (n1 + n_spill)  # the prediction's extra vertices on stuff count against it
    assert (inst == 2).any()  # instance 2 stays exact: IoU 1
    assert out["mesh_mcov"] == pytest.approx((iou1 + 1.0) / 2) and out["mesh_mcov"] < 1.0



def test_observed_gt_vertices_face_the_camera_where_the_mesh_is_one_sided():
    """A flat box on the floor (4 cm, like a chair leg's end): its bottom face is within the
    depth margin of what the camera sees, but faces the floor, so no camera above sees it;
    the floor quad counts whichever way it is wound."""
    from panrecon_jax.data import primitives as prim
    from panrecon_jax.data import raycast
    from panrecon_jax.evaluation.labels3d import observed_part

    c2w = raycast.look_at(np.array([0.0, -1.5, 1.5]), np.zeros(3))[None]
    for floor_y in ((0, 1, 0), (0, -1, 0)):  # the floor quad wound up, then down
        parts = prim.PartSet.pack([
            prim.Part(prim.QUAD, (0, 0, 0), (1.0, 1.0, 0), R=prim.axes_matrix((1, 0, 0), floor_y),
                      semantic=1),
            prim.Part(prim.BOX, (0, 0, 0.02), (0.1, 0.1, 0.02), semantic=2, instance=1)])
        mesh = prim.labelled_mesh(parts, max_edge=0.05)
        depth = raycast.render_frames(parts, K[0], c2w, 128, 128)["depth"]
        v, inst = np.asarray(mesh.vertices), mesh.vertex_attributes["instance"]
        bottom = (inst == 1) & (v[:, 2] < 1e-9) & (np.abs(v[:, :2]) < 0.1 - 1e-9).all(1)
        top = (inst == 1) & (v[:, 2] > 0.04 - 1e-9)
        near_floor = (inst == 0) & (np.abs(v[:, 0]) < 0.3) & (v[:, 1] < -0.3)
        assert bottom.sum() >= 4 and top.any() and near_floor.any()

        seen = observed_part(mesh, K=K, c2w=c2w, depth=depth)
        seen_box = {tuple(p) for p, i in zip(np.round(seen.vertices, 9),
                                              seen.vertex_attributes["instance"]) if i == 1}
        seen_all = {tuple(p) for p in np.round(seen.vertices, 9)}
        as_set = lambda m: {tuple(p) for p in np.round(v[m], 9)}  # noqa: E731
        assert as_set(top) <= seen_box and as_set(near_floor) <= seen_all
        assert not as_set(bottom) & seen_box  # under the box, on the floor: never seen
        # without the mark (a scan's mesh, orientation unknown) depth alone keeps the bottom
        del mesh.vertex_attributes["one_sided"]
        plain = observed_part(mesh, K=K, c2w=c2w, depth=depth)
        plain_box = {tuple(p) for p, i in zip(np.round(plain.vertices, 9),
                                               plain.vertex_attributes["instance"]) if i == 1}
        assert as_set(bottom) & plain_box
