"""The synthetic street (KITTI-360-like): ~100 m drive, road/sidewalk/building/vegetation stuff.

Run:  python experiments/reconstruct.py --config configs/synthetic_street.py
      (depth is sparse LiDAR-like by default; --config.data.synthetic.street_depth=dense for dense)
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import base  # noqa: E402

from panrecon_jax.data.synthetic_street import STREET_CLASSES  # noqa: E402 (with the generator)


def outdoor(c) -> None:
    """Field, association, training and mesh settings at street scale (also configs/kitti360.py)."""
    c.field.sampling.band_m = 0.3
    c.field.sdf_tau_m = 0.5
    # exp(-beta s) at beta = 5/m (the room's) is e^10 at 2 m inside: at street scale the
    # free-space term then outweighs everything and stage 1 diverged (sdf_far 9e3 by step 25)
    c.field.sdf_beta = 1.0
    c.field.sdf_init = "ground_plane"  # no sphere in the box holds a 160 m drive's cameras
    c.field.background = "sky"  # no depth returns from the sky, but it has a colour
    c.association.visibility_tol_m = 0.3
    # stage 2 on stage 1's fixed geometry (the room's default) at twice the room's steps: a
    # frozen step is 0.18 s against 0.72 s, so street seeds 0-2 take stage 2 in ~130 s instead
    # of ~270 s (docs/method.md); every label mean within its seeds' spread of the trained one
    c.train.stage2_frozen = True
    c.train.stage2_steps = 760
    # every sample's gradient: at the 16 heaviest (the room's default) street seed 0 ran
    # 794 -> 660 s but its Chamfer-L1 went 14.4 -> 21.1 cm (Acc 9.5 -> 20.0): the colour head
    # must train on the light samples that cross free space, their eikonal alone does not
    # bring it back, and colour there costs what the gradient saves (docs/method.md)
    c.field.grad_samples = 0
    # LiDAR depth covers ~8 % of the pixels, so a uniform batch gave the depth and SDF losses
    # ~160 of its 2048 rays: half of each batch comes from the pixels with depth (street seed
    # 0, stage 1: Chamfer-L1 30.2 -> 16.6 cm, F@5cm 0.42 -> 0.55; 0.75: 15.6 cm, 0.54)
    c.train.depth_ray_share = 0.5
    # marching cubes at 256 along a 160 m drive is a 65 cm voxel: people, bicycles and poles
    # were not in the mesh, so the association (on the mesh) had nothing to give them. Street
    # seed 0's stage-1 field at 256 / 512 / 1024: Chamfer-L1 15.6 / 14.1 / 13.9 cm (at share
    # 0.75), association mesh mCov 20.1 / 30.3 / 36.7, mesh mIoU 21.4 / 31.8 / 37.5 (share
    # 0.5), association 15 / 27 / 70 s
    c.geometry.mesh_resolution = 1024
    # a car's masks bleed onto the road and the buildings around it in many views, so with
    # stuff competing in the node vote (the room's default) a car's superfaces went to the
    # road: street seeds 0 / 2, same stage-1 and perception outputs, mesh mCov 31.2 / 27.2
    # with it, 39.5 / 36.7 without; 2D metrics within 0.3 (docs/method.md)
    c.association.vote_stuff_competes = False
    # poles, people and bicycles hold < 1 % of the labelled pixels, and where a building's
    # masks spill onto them their own masks are outvoted: stage 2 learnt building on poles.
    # Stage 2's semantic loss class-balanced at power 0.25 (docs/method.md): street seeds
    # 0-2 on the same stage-1, perception and association outputs, mIoU 49.4 -> 54.1, PQ^s
    # 39.8 -> 43.0, mCov 27.7 -> 29.7 (power 0.5: 51.9, 38.8, 29.0)
    c.train.semantic_class_balance = 0.25
    # the scene box holds every depth return (the room's default trims 0.05 % at each end of
    # each axis as outliers; a LiDAR's range limit bounds its returns): trimmed, the street's
    # box ended 15 m short of the far end the last cameras see (seed 0: x 155 of 170 m), and
    # that GT, 2-10 m from any mesh, was half of Comp. Street seeds 0-2 from the same
    # perception outputs: Chamfer-L1 16.8 -> 14.5 cm (15.0 -> 9.5, 18.1 -> 15.4, 17.2 ->
    # 18.5), labels within their spread (docs/method.md)
    c.data.box_trim_percent = 0.0


def get_config():
    c = base.get_config()
    c.name = "synthetic_street"
    c.data.source = "synthetic_street"
    c.data.classes = STREET_CLASSES
    c.data.synthetic.num_frames = 100
    c.data.synthetic.fov_deg = 80.0
    outdoor(c)
    c.field.max_instances = 96  # the street has ~50 instances (+ slot 0)
    c.train.stage1_steps = 500  # 160 m of street: depth L1 0.28 m after 200 steps, still falling
    return c
