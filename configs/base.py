"""Every default of panrecon_jax, grouped by stage. Experiment configs import and patch it.

Run:  python experiments/reconstruct.py --config configs/base.py
(base.py is the synthetic room at the CPU defaults; `synthetic_room.py` names it.)
Values marked "ours" are where the paper is silent (docs/method.md).
"""

import ml_collections

# The room's prompt list, "name | prompt words | thing/stuff | r,g,b" in id order 1..C; it
# lives with the generator so its labels and this list cannot drift apart.
from panrecon_jax.data.synthetic_room import ROOM_CLASSES  # noqa: E402,F401


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.name = "synthetic_room"
    c.seed = 0
    c.workdir = ""  # default: runs/<name>

    # ---------------- data ----------------
    c.data = d = ml_collections.ConfigDict()
    d.source = "synthetic_room"  # synthetic_room | synthetic_street | scannet | kitti360 | sevenscenes | replica | replica_nice | tum | nerfstudio
    d.path = ""  # dataset folder for real sources
    d.scene = ""  # e.g. scene0087_02 for ScanNet, 2013_05_28_drive_0000_sync for KITTI-360
    d.frame_stride = 1
    d.max_frames = 0  # 0 = all frames
    d.first_frame = 0  # kitti360: the segment starts at this frame number (file 0000000250 = 250); earlier frames are skipped before stride / max_frames (ours)
    d.depth_scale = 1000.0  # raw depth units per metre for PNG depth (ScanNet, 7-Scenes)
    d.depth_max = 0.0  # metres; depth beyond is dropped (0 = keep all)
    # (fx, fy, cx, cy) pixels at the loaded (depth) resolution, replacing the loader's own K;
    # () = the dataset's file or published default (ours)
    d.intrinsics = ()
    d.max_time_diff_s = 0.02  # TUM RGB-D: rgb / depth / pose timestamps associated within this
    d.test_every = 8  # every k-th frame is held out for evaluation (0 = none)
    d.box_trim_percent = 0.05  # the scene box: depth returns dropped at each end of each axis, in percent, as outliers (ours)
    d.classes = ROOM_CLASSES  # the prompt list / class registry, in id order 1..C
    # Replica label ids -> names (index = raw id, 0 = void), mapped onto d.classes by name (ours)
    d.label_names = ()
    d.raw_labels = False  # no label_names: keep raw label ids as class ids 1..C, else skip (ours)
    d.synthetic = s = ml_collections.ConfigDict()
    s.num_frames = 100
    s.height = 240
    s.width = 320
    s.fov_deg = 70.0
    s.street_length_m = 100.0
    s.street_depth = "lidar"  # lidar (sparse, like projected Velodyne) | dense
    s.mesh_subdivisions = 2
    s.offpath_frames = 12  # held-out views off the training path (Scene.offpath; 0 = none)
    # Simulated sensor (panrecon_jax/data/sensor.py): realistic | clean. realistic: the method
    # gets noisy depth / RGB and drifted poses; exact ones go to Scene.gt_depth / gt_c2w
    # (evaluation only). Values are ours unless a source is named.
    s.sensor = "realistic"
    # depth camera (room, dense street): axial noise sigma_z = a + b (z - z0)^2 m (Kinect,
    # Nguyen et al. 2012), disparity steps of q px at the sensor's native f and baseline
    # (Kinect v1: 1/8 px, 580 px, 7.5 cm): z step = q z^2 / (f B)
    s.depth_sigma_a_m = 0.0012
    s.depth_sigma_b_per_m2 = 0.0019
    s.depth_sigma_z0_m = 0.4
    s.depth_disparity_step_px = 0.125  # 0 = no quantisation
    s.depth_focal_px = 580.0
    s.depth_baseline_m = 0.075
    s.depth_min_m = 0.3  # depth camera range (m); nothing outside it (the street: no limit)
    s.depth_max_m = 8.0
    s.grazing_deg = 78.0  # ray-normal angle with 50% dropout ...
    s.grazing_soft_deg = 2.0  # ... over a logistic of this width (deg)
    s.edge_deg = 85.0  # depth steps steeper than a surface at this angle are edges: dropped
    s.dark_level = 0.12  # luminance (0-1) below which returns get lost, linearly to black ...
    s.dark_drop = 0.8  # ... where the loss probability reaches this
    s.hole_scale_px = 6.0  # correlation length of those holes (px)
    s.lidar_sigma_m = 0.02  # LiDAR range noise std (street), HDL-64E class
    # colour camera: shot noise of a full well, read noise (electrons); a smooth AR(1)
    # per-frame exposure and white balance (log-gain std, lag-1 correlation; clipped at
    # +-15%); motion blur over this share of the image motion to the next frame
    s.rgb_full_well_e = 2000.0
    s.rgb_read_noise_e = 6.0
    s.exposure_sigma = 0.07
    s.white_balance_sigma = 0.03
    s.exposure_rho = 0.7
    s.motion_blur = 0.1
    s.motion_blur_max_px = 4.0
    # SLAM-like pose drift: RMS at the last frame (frame 0 exact), smoothness of its walk
    s.drift_trans_m = 0.02
    s.drift_rot_deg = 0.3
    s.drift_smooth = 0.9

    # ---------------- perception ----------------
    c.perception = p = ml_collections.ConfigDict()
    p.masks = ml_collections.ConfigDict()
    p.masks.backend = "simulated"  # simulated | precomputed | onnx
    p.features = ml_collections.ConfigDict()
    p.features.backend = "simulated"  # simulated (pixel-only DINOv2 stand-in) | oracle (reads GT labels) | precomputed | onnx | none
    p.features.pca_dim = 64
    p.features.pca_samples = 200_000  # feature vectors sampled across frames to fit the PCA
    p.features.keep_raw = False  # keep per-frame raw features after the PCA (ours)
    p.overlays = True  # colour overlays under perception/overlays/
    p.overlay_alpha = 0.5  # share of the class colour in an overlay (ours)
    p.simulated = ml_collections.ConfigDict()
    p.simulated.preset = "realistic"  # easy | realistic | hard
    # Failure-mode knobs of the simulated masks (ours); -1 = the preset's value (see
    # panrecon_jax/perception/simulated_masks.py for what each does).
    for knob in ("stuff_miss", "min_region", "miss_base", "miss_small", "miss_border",
                 "confusion", "boundary_px", "jagged", "over_seg", "under_seg", "false_pos",
                 "score_noise"):
        p.simulated[knob] = -1.0
    for knob in ("miss_far", "miss_occluded", "bleed"):  # distance, occlusion, mask bleeding
        p.simulated[knob] = -1.0
    # share of each failure mode that is per object (drawn once per GT object, 1 = the same
    # error in every view, 0 = independent per frame) (ours)
    p.simulated.persistence = 0.5
    p.simulated.feature_noise = 0.6  # oracle features only (features.backend=oracle): noise amplitude (ours)
    p.simulated.feature_instance = 0.3  # oracle only: instance offset length vs unit class embedding (ours)
    p.simulated.feature_similarity = 0.5  # oracle only: cosine of look-alike class embeddings (ours)
    p.precomputed = ml_collections.ConfigDict()
    p.precomputed.path = ""  # folder of <name>.instance.png / .json [/ .semantic.png / .npy]
    p.onnx = ml_collections.ConfigDict()
    p.onnx.groundingdino = ""
    p.onnx.vocab = ""
    p.onnx.sam_encoder = ""
    p.onnx.sam_decoder = ""
    p.onnx.dinov2 = ""
    p.onnx.box_threshold = 0.35
    p.onnx.text_threshold = 0.25
    p.onnx.nms_iou = 0.5
    p.onnx.max_box_area = 0.9  # boxes covering more of the image are dropped (ours)
    p.onnx.gdino_short_side = 800  # Grounding DINO resize (dynamic-size exports)
    p.onnx.gdino_max_side = 1333
    p.onnx.dinov2_patch = 14
    p.onnx.providers = "CPUExecutionProvider"  # comma-separated onnxruntime providers

    # ---------------- field ----------------
    c.field = f = ml_collections.ConfigDict()
    # CPU defaults (ours): T = 2^18 geometry rows (PR++: 2^22); the colour volume is coarser
    # (12 levels to 512, 2^17 rows): the per-step Adam / scatter cost scales with table rows
    f.geometry = ml_collections.ConfigDict(dict(levels=16, features=2, log2_table=18,
                                                base_res=16, max_res=2048))
    f.color = ml_collections.ConfigDict(dict(levels=12, features=2, log2_table=17,
                                             base_res=16, max_res=512))
    # label volumes (PR++: L=8, F=4, 16 -> 1024); CPU T = 2^17 (ours): labels are piecewise
    # constant, and 2^19 cost 15% more per stage-2 step for 1.4 PQ^s on the room
    f.semantic = ml_collections.ConfigDict(dict(levels=8, features=4, log2_table=17,
                                                base_res=16, max_res=1024))
    f.instance = ml_collections.ConfigDict(dict(levels=8, features=4, log2_table=17,
                                                base_res=16, max_res=1024))
    f.sdf_hidden = 128
    f.sdf_layers = 1
    f.geo_feature_dim = 15  # extra SDF-head outputs fed to the semantic head
    f.softplus_beta = 100.0
    f.color_hidden = 128
    f.color_layers = 3
    f.dir_degree = 4  # spherical-harmonics degree of the view-direction encoding
    f.semantic_hidden = 128
    f.semantic_layers = 1
    f.instance_hidden = 128
    f.instance_layers = 1
    f.feature_dim = 64  # distilled DINO feature (PCA dimension)
    f.feature_propagation = True  # distil DINO features into v (False: no feature loss, the class loss trains v end to end; the paper's ablation)
    f.semantic_feature_grad = 1.0  # class-loss gradient share into v: 1 = the paper's co-supervision (0 = detached v: honest room s0 mIoU 31 vs 82, docs/method.md)
    f.max_instances = 64  # instance slots incl. slot 0 = none
    f.init_s0 = 0.4  # xi = exp(10 s0)
    f.sphere_init_radius = 0.5  # SDF initialised as a sphere (normalised units), ours
    f.sphere_inside_out = True  # init SDF = r - |x|: cameras inside a room start in free space (ours)
    f.label_samples = 8  # label heads at each ray's 8 heaviest samples of 35, not all (ours: labels use detached weights)
    f.grad_samples = 16  # SDF gradient (normals, eikonal) and colour at each ray's 16 heaviest samples of 35 (0 = all; ours: room s0-2 same quality, stage-1 step -26%; 8 costs geometry, docs/method.md)
    f.background = "none"  # none | sky: a learned colour per direction for rays that hit nothing (outdoor) (ours)
    # the sky head: SH(view dir) -> sky_layers x sky_hidden ReLU -> rgb; 0 layers = one linear
    # layer (ours). 2 x 64 removed the street's canopy of floaters (seeds 0-2: Chamfer-L1 14.5
    # -> 11.3 cm) but painted upper facades as sky: mIoU 53.9 -> 52.0, PQ^s 43.2 -> 41.9,
    # off-path PQ^s 20.0 -> 15.0 (docs/method.md), so the linear sky stays
    f.sky_hidden = 64
    f.sky_layers = 0
    f.sdf_init = "sphere"  # sphere | ground_plane (outdoor: the half-space above the road, data/ground.py) (ours)
    f.ground_plane = ()  # (n_x, n_y, n_z, height_m) world plane for ground_plane; () = estimated from depth
    f.sampling = ml_collections.ConfigDict()
    f.sampling.n_band = 10  # samples in [d - band, d + band]
    f.sampling.band_m = 0.1
    f.sampling.n_uniform = 15
    f.sampling.n_importance = 10
    f.sampling.near_m = 0.05
    f.sampling.far_m = 0.0  # 0 = the scene box along the ray
    f.sdf_tau_m = 0.15
    f.sdf_beta = 5.0  # exp(-beta s) term of the free-space SDF loss

    # ---------------- train ----------------
    c.train = t = ml_collections.ConfigDict()
    t.stage1_steps = 330  # ours: room -> Chamfer-L1 < 2 cm, F@5cm > 0.95 within 4 min on 2 cores (350: 3.1-4.0 min)
    t.stage2_steps = 380  # ours: labels on the stage-1 geometry (340: room mIoU 75.7, PQ^s 72.2); the run within 10 min
    t.steps = -1  # if >= 0, overrides the step count of every stage (quick runs)
    t.batch_rays = 2048  # ours: fixed per-step costs (Adam on the tables) favour bigger batches on CPU
    t.lr_grid = 1e-2
    t.lr_decoder = 2e-4 * 10  # ours: PR++ hard-codes 2e-4 for 20k+ steps; short CPU runs need more
    t.geometry_lr_scale = 1.0  # x lr_grid / lr_decoder for the geometry table and SDF head (ours; the street keeps 1: 0.3 trained slower)
    t.lr_xi = 1e-2  # ours: PR++ 1e-3 over 20k+ steps; in a few hundred xi barely sharpens
    t.lr_decay_final = 0.1  # exponential decay to this fraction at the last step
    # distortion: mip-NeRF 360's loss on weight spread along each ray (ours, off = the paper)
    t.weights = ml_collections.ConfigDict(dict(depth=2.5, sdf_near=30.0, sdf_far=10.0,
                                               eikonal=1.0, color=30.0, semantic=80.0,
                                               instance=80.0, feature=80.0, distortion=0.0))
    t.stage2_init = "stage1"  # stage1 | scratch
    # stage 2 from stage 1 continues the geometry at stage 1's final rate (ours; 0.1 = lr_decay_final): a restart at
    # the full rate moved every table entry by ~lr in the first Adam steps and undid stage 1
    # (room depth L1 0.010 -> 0.125 m at step 50; street 0.17 -> 15 m)
    t.stage2_geometry_lr_scale = 0.1
    # ours: stage 2 trains the label branches only, on stage 1's fixed geometry, colour and temperature: 0.31 s
    # a step instead of 1.08 s, room seeds 0-2 within 0.7 points of training them on (docs/method.md)
    t.stage2_frozen = True
    t.log_every = 50
    t.ckpt_every = 500
    t.ckpt_every_s = 120.0  # also checkpoint after this many seconds (a kill loses at most this; 0 = steps only)
    t.debug_nan_at_step = -1  # testing hook: the loss of this step is NaN (-1 = off)
    # share of each batch drawn from the pixels with depth; the rest uniform over all pixels
    # (0 = uniform, the paper; ours: sparse LiDAR gives few percent of rays a depth target)
    t.depth_ray_share = 0.0
    t.eikonal_samples = 0  # extra random points for the eikonal term (0 = ray samples only)
    # stage 2's semantic loss weights each class by (median share / its share of the labelled
    # pixels) ** this, clipped to [1 / max, max] (0 = unweighted, the paper; docs/method.md)
    t.semantic_class_balance = 0.0
    t.semantic_class_weight_max = 10.0
    t.device_frames_gib = 2.0  # training frames above this stay on the host (memory-mapped), each step's rays gathered there (train/batcher.py)
    t.devices = 1  # data-parallel devices: 1 = one, 0 = all local, n = the first n (rays sharded; train/parallel.py)
    # multi-host training (train/distributed.py): jax.distributed over all processes' devices,
    # each process holds its share of the frames, process 0 writes (README, "Several devices")
    t.distributed = False
    t.coordinator_address = ""  # host:port of process 0; "" = from SLURM / Open MPI / JAX_COORDINATOR_ADDRESS
    t.num_processes = 0  # 0 = from the cluster environment (SLURM, Open MPI)
    t.process_id = -1  # -1 = from the cluster environment (SLURM, Open MPI)

    # ---------------- geometry ----------------
    c.geometry = g = ml_collections.ConfigDict()
    g.mesh_resolution = 256  # marching-cubes grid along the longest axis
    g.chunk = 65536  # points per SDF query chunk (fixed, no recompiles)
    g.min_fragment_frac = 0.002  # drop pieces with fewer faces than this share of the largest (0.01 dropped the hanging lamp)
    g.box_pad_frac = 0.03  # pad the meshing box by this share of its extent: walls lie on the depth box (ours)
    g.block = 4  # cells per coarse block edge (even) of the coarse-to-fine grid (ours)
    g.coarse_margin = 1.5  # refine blocks with |sdf(centre)| <= this many half diagonals (ours)

    # ---------------- association ----------------
    c.association = a = ml_collections.ConfigDict()
    a.method = "graph"  # graph | tracking | linear_assignment (Panoptic Lifting) | contrastive (Contrastive Lift) | gt_boxes (REFERENCE: reads GT boxes)
    a.class_vote = True  # class-vote correction of the 2D semantic labels (False: perception's own classes; the paper's ablation)
    # the vote rewrites an instance's masks only if its class holds this share of the score-weighted
    # votes, else each mask keeps its own (0 = always: the paper). Ours: 0.9, the smallest share
    # tried (0, 0.5-0.95) that lowered per-frame mIoU at no persistence (0-1) on room seeds 0-2 (a
    # look-alike called the wrong class in most views wins 0.67-0.89 of its votes; 0.95 keeps less
    # of the gain at persistence 0-0.5; experiments/association_quality.py)
    a.class_vote_min_share = 0.9
    a.gt_box_min_share = 0.5  # gt_boxes reference: a mask joins the GT box holding at least this share of its depth points (ours)
    a.contrastive_temperature = 0.1  # contrastive: temperature of the supervised-contrastive loss on unit embeddings (ours)
    a.contrastive_min_cluster = 0.005  # contrastive: HDBSCAN min_cluster_size as a share of the clustered thing vertices (ours)
    a.contrastive_max_points = 20000  # contrastive: at most this many thing vertices (random sample) are clustered; all take their nearest centre (ours)
    a.fh_k = 0.01  # Felzenszwalb threshold (ScanNet segmentator)
    a.fh_min_size = 20
    a.mask_cut_weight = 0.1  # + this x (share of frames whose masks cut a mesh edge) on the FH edge weights (ours; 0 = normals only, the paper; 0.03-0.5 all give room mCov 0.77-0.78)
    a.visibility_tol_m = 0.05  # ours
    a.overlap_threshold = 0.5  # U above which a node votes for the centre (ours)
    # each thing mask also counts the unmasked pixels within this many mesh cells of it (at the
    # pixel's depth) for the overlaps: a thin thing's mesh is wider than its mask (ours; 0 = off;
    # street seeds 0-2: mIoU 54.8 -> 55.9, mesh mCov 37.8 -> 41.7; room PQ^s 66.8 -> 67.3; docs/method.md)
    a.mask_band_cells = 1.0
    a.mask_band_thin_only = True  # ... only masks too thin to reach overlap_threshold over a mesh one band wider (ours; False on the street: car mCov 64.1 -> 59.5)
    a.match_iou = 0.25  # 2D/3D IoU needed to associate (ours)
    a.clustering = "agglomerative"  # agglomerative (mask-level votes on node groups, ours) | components (the paper: connected components)
    a.min_instance_nodes = 1
    a.min_member_ratio = 0.2  # a node is a thing if in a mask in >= this share of its labelled views (ours)
    a.negative_min_labelled = 0.5  # nodes mostly on unknown pixels cast no -1 votes (ours)
    a.outside_max_overlap = 0.1  # U at most this counts as outside a mask for -1 votes (ours; paper: 0)
    a.min_edge_votes = 2  # an edge needs this many +1s besides a positive total (ours; paper: 1)
    # stuff classes whose surfaces face up (comma-separated names; "" = off; names not in the
    # class list are ignored): a superface of one of them that faces sideways or down (mean
    # normal . up below up_facing_min_cosine) joins the thing instance it borders most (ours;
    # room seeds 0-2: seat undersides and legs voted floor; association/orientation.py)
    a.up_facing_stuff = "floor"
    a.up_facing_min_cosine = 0.0
    a.up_facing_rounds = 3  # rounds of joining, so a chain (a leg under a seat's underside) joins too
    # an instance's parts that its own surface does not connect, each with at least this share of
    # its vertices and not its largest, take ids of their own (3D labels only; 0 = off; ours:
    # a wall patch the masks bleed onto, two chairs one mask covers; association/connectivity.py;
    # 0.1 / 0.2 / 0.3 tried on room seeds 0-2, docs/method.md)
    a.split_min_share = 0.1
    a.node_output = "vote"  # superface ids: vote of the associated 2D ids (ours) | clusters: graph clusters
    a.vote_min_share = 0.2  # the voted id must cover this share of a superface's labelled pixels (ours)
    # ... and at least as many of its pixels as the stuff classes together (ours: a wall superface a
    # lamp's mask grazes in some views stays wall; room seeds 0-2, docs/method.md)
    a.vote_stuff_competes = True
    a.pixel_stride = 1  # association reads every k-th pixel (ours; 1 is fast enough at 640x480)
    a.render_fallback_min_holes = 0.01  # render stage-1 depth where the sensor has holes, if more than this share (ours)
    # hole tracing skips sky: a grid of this many cells per edge of the tracing cube (a multiple of
    # geometry.block) marks where the stage-1 SDF may have a surface; rays that pass none are not
    # traced (geometry/views.py EmptySpace). 0 = trace every hole (ours: off; at 256 on a 20-frame
    # 160x120 street it left 44% of sky holes untraced but saved less time than its build took)
    a.sky_cells = 0
    # depth where the sensor has holes: field = sphere-trace every hole pixel on the stage-1 field;
    # mesh = a z-buffer raster of the stage-1 mesh's faces (ours; visibility.mesh_depth; sky: no
    # face, 0). 20-frame 160x120 street, seeds 0-2: hole depth 22-25 s -> 0.4-0.7 s, 2D mIoU and
    # PQ equal, 3D mCov 0.113 -> 0.109 (within the seeds' 0.07-0.15 spread); the benchmark street
    # (88 frames of 320x240, 75% holes): ~30 min of tracing -> ~30 s, so mesh is the default
    a.hole_depth = "mesh"

    # ---------------- eval ----------------
    c.eval = e = ml_collections.ConfigDict()
    e.protocol = "panoptic_lifting"  # panoptic_lifting | authors
    # how test views are rendered (ours): surface = heads at the sphere-traced surface, the
    # export's own test renders (re-rendered if missing or scaled); volume = composited as trained
    e.render = "surface"
    e.mesh_samples = 200_000
    e.fscore_threshold_m = 0.05
    e.cull_margin_m = 0.05  # mesh points up to this far behind observed depth count as seen (ours)
    e.mesh_label_max_dist_m = 0.0  # GT vertices farther from the prediction: misses; 0 = off (ours)

    # ---------------- export ----------------
    c.export = x = ml_collections.ConfigDict()
    x.render_scale = 1.0
    x.path_frames = 24  # novel views along a smooth path
    x.path_scale = 0.5  # path views at this share of the test-view size (ours: they are for looking at)
    x.glb = True
    # thing pixels / vertices take their best instance and its class from the association's
    # vote, so an instance is one panoptic segment (ours; False: independent argmaxes)
    x.consistent_panoptic = True
    # mesh vertex labels: field = the heads at the vertex; association = the association's
    # 3D class and instance of the nearest stage-1 vertex, the field's where it has no class
    # (ours: experiments/mesh_label_gap.py; per-frame baselines have no 3D labels: field)
    x.vertex_labels = "association"
    # rendered views' labels (export and the eval's surface renders): association = the same rule
    # at the surface each pixel hits (its nearest stage-1 vertex's 3D class and instance, the
    # field's heads where the association has no class); field = the heads at the hit (the
    # paper). Ours: association; seeds 0-2, same outputs up to the export, field -> association:
    # street PQ^s 43.2 -> 46.3, mIoU 53.9 -> 54.8, mCov 29.4 -> 33.9; room 66.4 -> 66.8,
    # 80.6 -> 82.4, 78.0 -> 80.2 (docs/method.md)
    x.render_labels = "association"
    # rendered views (export, and the eval's scored views): a (class, instance) segment under this
    # share of a view's pixels is left unlabelled, 2D panoptic post-processing (ours; 0 = off;
    # room seeds 0-2: PQ^s 61.9 -> 66.7 at 0.001, mIoU and mCov unchanged; 0.0005-0.002 alike)
    x.min_segment_share = 0.001
    x.trace_start_voxels = 3.0  # renders: each ray's sphere trace begins 3 mesh voxels in front of the field's own mesh (its raster depth), not at the camera; 0 = at the camera (ours: room s0-2 PQ^s 66.6 vs 66.8, trace -47%)
    x.trace_step_voxels = 0.5  # renders: from that start the march's smallest step is at most this many mesh voxels (z-depth) until 2 margins past it, so it does not jump over a thing the mesh holds (a street pole: docs/method.md); 0 = the [near, far] step throughout (ours)
    x.viewer = True  # export/viewer.html: self-contained three.js page (export/viewer.py)
    x.viewer_max_faces = 150_000  # the page's mesh is decimated above this (about 4 MB of HTML)
    x.scannet = True  # export/scannet/: ScanNet benchmark label files (export/scannet.py)
    x.scannet_mesh = ""  # PLY whose vertices get the labels (nearest vertex); "" = our own mesh
    x.scannet_scene = ""  # file name stem of the ScanNet files; "" = config.data.scene or config.name

    # ---------------- pipeline ----------------
    c.pipeline = pl = ml_collections.ConfigDict()
    pl.stop_after = ""  # perception | stage1 | association | stage2 | export | eval
    pl.rerun = ""  # comma-separated stages to recompute even when complete
    pl.profile_dir = ""  # jax.profiler traces of every stage run here, <dir>/<stage>/; "" = off (panrecon_jax/profiling.py)
    pl.profile_steps = 5  # with profile_dir: steps traced per training stage, after the compiling first
    # JAX's persistent compilation cache, one folder per CPU under this (panrecon_jax/compile_cache.py):
    # a later run of the same shapes loads its executables instead of compiling them; "" = off
    pl.compile_cache_dir = "~/.cache/panrecon_jax/xla"
    pl.compile_cache_min_s = 0.3  # only programs that took this long to compile are kept
    pl.compile_cache_gib = 2.0  # least recently used programs are dropped above this size
    return c
