"""Every input of a run checked before its first training step (docs/stages.md).

`pipeline.checked_run` calls `config_problems` (no file is read) and then, when some stage
will run, `input_problems`: the scene loads, every frame file is sound, the split leaves
frames to train and test on, and the perception inputs (precomputed masks and features,
model files) exist and fit the frames and the prompt list. Stage 1 needs no labels but runs first, so the masks are
checked here, not after 10 minutes of training. Every problem found goes into one
`UserInputError`, one line each, naming the file or config key and what was expected.

Cost on a real scene: every frame file's header and end marker is read (PNG IHDR and IEND,
JPEG SOF and EOI: a few KB per file, no decode), which catches truncated files, 8-bit depth
and sizes; a spread of up to `DECODE_SAMPLE` colour frames is decoded in full (depth: the
Scene's own sample). Precomputed masks: every frame's files, PNG header and whole JSON
(classes against the prompt list); a spread of up to `MASK_DECODE_SAMPLE` frames is decoded
in full, ids in the PNG against the JSON (the perception stage checks the rest when it reads
them). Feature files are read by their .npy header only.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from panrecon_jax.errors import UserInputError

DECODE_SAMPLE = 64  # colour frames decoded in full, spread over the scene
MASK_DECODE_SAMPLE = 500  # precomputed mask frames decoded in full (the others: header, JSON)
MAX_LINES = 60  # problems listed in one error; the rest are counted
FILES_PER_PROBLEM = 5  # files named per identical problem; the rest are counted
MIN_TRAIN_FRAMES = 1
EVAL_RENDERS = ("surface", "volume")  # stages.py: how test views are rendered
SDF_INITS = ("sphere", "ground_plane")  # train/loop.py: sdf_init_plane
STAGE2_INITS = ("stage1", "scratch")  # train/loop.py and stages.py
HOLE_DEPTHS = ("field", "mesh")  # stages.py _fallback_depth
VERTEX_LABELS = ("field", "association")  # stages.py _mesh_labels


def _choices() -> dict[str, Sequence[str]]:
    """{config key: allowed names}, from the modules that dispatch on each key."""
    from panrecon_jax.association.associate import METHODS, NODE_OUTPUTS
    from panrecon_jax.association.graph import CLUSTERINGS
    from panrecon_jax.data.load import SOURCES
    from panrecon_jax.data.synthetic_street import DEPTH_MODES
    from panrecon_jax.evaluation.panoptic import PROTOCOLS
    from panrecon_jax.field.model import BACKGROUNDS
    from panrecon_jax.perception.simulated_masks import PRESETS
    from panrecon_jax.perception.stage import FEATURE_BACKENDS, MASK_BACKENDS
    from panrecon_jax.pipeline import STAGES

    return {
        "data.source": SOURCES, "data.synthetic.street_depth": DEPTH_MODES,
        "perception.masks.backend": MASK_BACKENDS,
        "perception.features.backend": FEATURE_BACKENDS,
        "perception.simulated.preset": tuple(PRESETS),
        "field.background": BACKGROUNDS, "field.sdf_init": SDF_INITS,
        "train.stage2_init": STAGE2_INITS,
        "association.method": METHODS, "association.clustering": CLUSTERINGS,
        "association.node_output": NODE_OUTPUTS,
        "association.hole_depth": HOLE_DEPTHS, "export.vertex_labels": VERTEX_LABELS,
        "export.render_labels": VERTEX_LABELS,
        "eval.protocol": tuple(PROTOCOLS), "eval.render": EVAL_RENDERS,
        "pipeline.stop_after": ("", *STAGES),
    }


def _value(config, dotted: str):
    node = config
    for part in dotted.split("."):
        node = node[part]
    return node


def _leaves(node, prefix: str = ""):
    """(dotted key, value) of every leaf of a ConfigDict or dict."""
    for key, value in node.items():
        if hasattr(value, "items"):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield prefix + key, value


class Problems:
    """Collects problems; identical ones for many files are listed once with the files."""

    def __init__(self):
        self.lines: list[str] = []
        self.by_problem: dict[str, list[Path]] = {}

    def add(self, *lines: str) -> None:
        self.lines += [str(line) for line in lines]

    def add_error(self, error: Exception) -> None:
        self.add(*(error.problems if isinstance(error, UserInputError) else [str(error)]))

    def add_files(self, found: dict[str, list[Path]]) -> None:
        for problem, paths in found.items():
            self.by_problem.setdefault(problem, []).extend(paths)

    def all_lines(self) -> list[str]:
        out = list(self.lines)
        for problem, paths in self.by_problem.items():
            named = ", ".join(str(p) for p in paths[:FILES_PER_PROBLEM])
            more = (f" and {len(paths) - FILES_PER_PROBLEM} more files"
                    if len(paths) > FILES_PER_PROBLEM else "")
            out.append(f"{named}{more}: {problem}")
        return out


# ---- config -------------------------------------------------------------------------------
def config_problems(config) -> list[str]:
    """Problems of the config alone (names, lists, classes, numbers, workdir); reads no input."""
    from panrecon_jax.config import base_defaults, workdir_of
    from panrecon_jax.data.classes import ClassRegistry
    from panrecon_jax.pipeline import STAGES

    out = []
    for key, allowed in _choices().items():
        value = _value(config, key)
        if value not in allowed:
            out.append(f"config.{key}={value!r} is not one of {list(allowed)}")
    for key, default in _leaves(base_defaults()):
        try:
            value = _value(config, key)
        except KeyError:
            continue
        if isinstance(default, (tuple, list)) and not isinstance(value, (tuple, list)):
            out.append(f"config.{key} must be a list (tuple), got the "
                       f"{type(value).__name__} {value!r}; e.g. ({value!r},) for one entry")
    if isinstance(config.data.classes, (tuple, list)):
        try:
            ClassRegistry.from_specs(config.data.classes)
        except ValueError as e:
            out += [line if line.startswith("config.data.classes") else
                    f"config.data.classes: {line}" for line in str(e).splitlines()]
    rerun = [s.strip() for s in str(config.pipeline.rerun).split(",") if s.strip()]
    unknown = [s for s in rerun if s not in STAGES]
    if unknown:
        out.append(f"config.pipeline.rerun names unknown stages {unknown}; stages: {list(STAGES)}")
    for key, what in (("export.min_segment_share", "of a view's pixels in [0, 1) (0 = keep "
                                                   "every segment)"),
                      ("train.depth_ray_share", "of each batch in [0, 1) drawn from the pixels "
                                                "with depth (0 = a uniform draw)")):
        share = _value(config, key)
        if not 0.0 <= share < 1.0:
            out.append(f"config.{key}={share!r}: expected a share {what}")
    if int(config.field.sky_layers) < 0 or int(config.field.sky_hidden) < 1:
        out.append(f"config.field.sky_layers={config.field.sky_layers!r}, "
                   f"field.sky_hidden={config.field.sky_hidden!r}: expected sky_layers >= 0 "
                   "(0 = one linear layer) and sky_hidden >= 1 units")
    for key in ("field.grad_samples", "field.label_samples"):
        if int(_value(config, key)) < 0:
            out.append(f"config.{key}={_value(config, key)!r}: expected a count of samples "
                       ">= 0 (0 = every sample)")
    for key, low, what in (
            ("train.semantic_class_balance", 0, "a power >= 0 (0 = no class weights)"),
            ("train.semantic_class_weight_max", 1, ">= 1"),
            ("export.trace_start_voxels", 0, ">= 0 mesh voxels (0 = trace from the camera)"),
            ("export.trace_step_voxels", 0, ">= 0 mesh voxels (0 = the march's own step)"),
            ("pipeline.compile_cache_min_s", 0, ">= 0 seconds of compilation")):
        if float(_value(config, key)) < low:
            out.append(f"config.{key}={_value(config, key)!r}: expected {what}")
    if not float(config.pipeline.compile_cache_gib) > 0:
        out.append(f"config.pipeline.compile_cache_gib={config.pipeline.compile_cache_gib!r}: "
                   "expected a size > 0 GiB (compile_cache_dir='' turns the cache off)")
    if int(config.pipeline.profile_steps) < 1:
        out.append(f"config.pipeline.profile_steps must be >= 1 (training steps traced with "
                   f"pipeline.profile_dir), got {config.pipeline.profile_steps}")
    d = config.data
    for key, ok, expected in (("frame_stride", d.frame_stride >= 1, ">= 1"),
                              ("max_frames", d.max_frames >= 0, ">= 0 (0 = all)"),
                              ("first_frame", d.first_frame >= 0, ">= 0 (a frame number)"),
                              ("depth_scale", d.depth_scale > 0, "> 0 raw units per metre"),
                              ("depth_max", d.depth_max >= 0, ">= 0 m (0 = keep all)"),
                              ("test_every", d.test_every >= 0, ">= 0 (0 = no test views)"),
                              ("box_trim_percent", 0 <= d.box_trim_percent < 50,
                               "a percentage in [0, 50) of the depth returns at each end")):
        if not ok:
            out.append(f"config.data.{key}={_value(config, 'data.' + key)!r}: expected {expected}")
    cells, block = config.association.sky_cells, config.geometry.block
    if cells and (cells < 0 or block < 2 or block % 2 or cells % block):
        out.append(f"config.association.sky_cells={cells!r}: expected 0 (off) or a positive "
                   f"multiple of config.geometry.block={block!r} (even)")
    if config.train.stage2_frozen and config.train.stage2_init != "stage1":
        out.append(f"config.train.stage2_frozen=True keeps stage 1's geometry fixed, but "
                   f"config.train.stage2_init={config.train.stage2_init!r} starts stage 2 from "
                   "scratch: set stage2_init='stage1' or stage2_frozen=False")
    if not config.train.device_frames_gib >= 0:
        out.append(f"config.train.device_frames_gib={config.train.device_frames_gib!r}: expected "
                   ">= 0 GiB (0 = training frames always on the host)")
    share = config.association.class_vote_min_share
    if not 0.0 <= share <= 1.0:
        out.append(f"config.association.class_vote_min_share={share!r}: expected a share in "
                   "[0, 1] (0 = the paper's vote, always)")
    cos = config.association.up_facing_min_cosine
    if not -1.0 <= cos <= 1.0:
        out.append(f"config.association.up_facing_min_cosine={cos!r}: expected a cosine in "
                   "[-1, 1] (0 = a superface facing sideways or down is not up-facing stuff)")
    share = config.association.split_min_share
    if not 0.0 <= share <= 1.0:
        out.append(f"config.association.split_min_share={share!r}: expected a share of an "
                   "instance's vertices in [0, 1] (0 = keep disconnected parts together)")
    band = config.association.mask_band_cells
    if not 0.0 <= band <= 10.0:
        out.append(f"config.association.mask_band_cells={band!r}: expected mesh cells in "
                   "[0, 10] (0 = the masks as perception gives them)")
    if not int(config.association.up_facing_rounds) >= 1:
        out.append(f"config.association.up_facing_rounds={config.association.up_facing_rounds!r}"
                   ": expected >= 1 (association.up_facing_stuff='' turns the step off)")
    if d.first_frame and d.source != "kitti360":
        out.append(f"config.data.first_frame={d.first_frame!r} selects a kitti360 segment; "
                   f"config.data.source={d.source!r} has no segments (set it to 0)")
    plane = config.field.ground_plane
    if isinstance(plane, (tuple, list)) and len(plane) not in (0, 4):
        out.append(f"config.field.ground_plane={tuple(plane)!r}: expected () or "
                   f"(n_x, n_y, n_z, height_m)")
    workdir = workdir_problem(workdir_of(config))
    if workdir:
        out.append(workdir)
    return out


def workdir_problem(folder: Path) -> str | None:
    """Why the run cannot write into `folder` (created if missing), None when it can."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".writable."):
            pass
    except OSError as e:
        return (f"workdir {folder} is not writable ({e.strerror or e}); choose another "
                f"--workdir (or config.workdir)")
    return None


def blocks_inputs(problems: Sequence[str]) -> bool:
    """True when a config problem makes loading the inputs meaningless (the data group)."""
    return any(line.startswith("config.data.") for line in problems)


def raise_if_any(problems: Sequence[str], what: str) -> None:
    """One UserInputError listing every problem (at most MAX_LINES lines), if there are any."""
    if not problems:
        return
    shown = list(problems[:MAX_LINES])
    if len(problems) > MAX_LINES:
        shown.append(f"... and {len(problems) - MAX_LINES} more problems")
    raise UserInputError([f"{what}: {len(problems)} problem{'s' * (len(problems) > 1)} found "
                          "before any training step:", *shown])


# ---- inputs -------------------------------------------------------------------------------
def input_problems(run, stages: Sequence[str], *, log: Callable[[str], None] | None = None
                   ) -> list[str]:
    """Every problem of the input files the given stages would read (see module docstring).

    `run` is a `pipeline.Run`; its scene is loaded here once and kept for the stages."""
    log = log or run.log
    problems = Problems()
    try:
        scene = run.scene
    except (UserInputError, ValueError, FileNotFoundError, KeyError) as e:
        problems.add_error(e)
        return problems.all_lines()
    _frame_problems(scene, problems, log)
    _box_problems(run, problems)
    train, test = run.split
    if len(train) < MIN_TRAIN_FRAMES:
        problems.add(f"{scene.num_frames} frames with config.data.test_every="
                     f"{run.config.data.test_every} leave {len(train)} training frames; a run "
                     f"needs at least {MIN_TRAIN_FRAMES} (raise test_every, or 0 = no test views)")
    if ({"export", "eval"} & set(stages) and int(run.config.data.test_every) > 0
            and len(test) == 0):
        problems.add(f"{scene.num_frames} frames with config.data.test_every="
                     f"{run.config.data.test_every} hold out no test frame; export and eval "
                     f"need one (lower test_every, or set it to 0)")
    if "perception" in stages and len(train):
        _perception_problems(run, scene.select(train), problems)
    return problems.all_lines()


def _box_problems(run, problems: Problems) -> None:
    """The workdir's scene box must be the one the config asks for: every stage's geometry
    lives in it, so a changed trim needs a new workdir."""
    from panrecon_jax.pipeline import stored_box_trim

    stored, want = stored_box_trim(run.dir), float(run.config.data.box_trim_percent)
    if stored is not None and stored != want:
        problems.add(f"config.data.box_trim_percent={want!r}, but {run.path('scene_norm.json')} "
                     f"holds the scene box of {stored!r}, which the run's stages were made in: "
                     f"use a new workdir for another box (or set it back to {stored!r})")


def _frame_problems(scene, problems: Problems, log: Callable[[str], None]) -> None:
    """Every frame file's header and end marker; a decoded spread of colour frames."""
    from panrecon_jax.data.readers import stack_problems

    for what, stack in (("colour", scene.rgb), ("depth", scene.depth),
                        ("semantic label", scene.semantic), ("instance label", scene.instance)):
        if stack is None:
            continue
        found, notes = stack_problems(stack, what)
        problems.add_files(found)
        for note in notes:
            log(f"  note: {note}")
    bad = {p for paths in problems.by_problem.values() for p in paths}
    n = scene.num_frames
    for i in np.unique(np.linspace(0, n - 1, min(n, DECODE_SAMPLE)).round().astype(int)):
        path = getattr(scene.rgb, "paths", [None] * n)[i]
        if path in bad:
            continue
        try:
            scene.rgb[int(i)]
        except (ValueError, FileNotFoundError) as e:
            problems.add_error(e)


def _mask_files_problem(paths: dict, name: str, registry, hw: tuple[int, int],
                        problems: Problems) -> None:
    """A precomputed mask frame without decoding its PNG: both files, the PNG header (size,
    one channel, 8/16 bit, not truncated) and the whole JSON (classes in the prompt list)."""
    from panrecon_jax.data.readers import image_header
    from panrecon_jax.perception.precomputed import read_instances, require_frame_files

    require_frame_files(paths, name)
    h = image_header(paths["instance"])
    if h.channels != 1 or h.bit_depth not in (8, 16):
        problems.add(f"{paths['instance']}: instance map must be a single-channel uint16 (or "
                     f"uint8) PNG, got {h.channels} channels of {h.bit_depth} bits")
    elif h.hw != tuple(hw):
        problems.add(f"{paths['instance']}: instance map is {h.width}x{h.height} (WxH) but the "
                     f"frame is {hw[1]}x{hw[0]}")
    elif not h.complete:
        problems.add(f"{paths['instance']}: truncated PNG (no IEND chunk)")
    read_instances(paths["json"], registry)


def _perception_problems(run, train_scene, problems: Problems) -> None:
    """The perception backends' inputs: precomputed files, model files, ground truth."""
    from panrecon_jax.perception.precomputed import frame_paths, read_frame_labels
    from panrecon_jax.perception.stage import prompt_registry

    p = run.config.perception
    masks, features = p.masks.backend, p.features.backend
    if "simulated" in (masks, features) and not train_scene.has_labels:
        problems.add(f"perception.masks/features.backend='simulated' simulates a detector from "
                     f"ground-truth labels, and scene {train_scene.name!r} has none; use "
                     f"'precomputed' or 'onnx'")
    onnx = p.onnx
    models = [(k, onnx[k]) for k in ("groundingdino", "vocab", "sam_encoder", "sam_decoder")
              if masks == "onnx"] + [("dinov2", onnx.dinov2)] * (features == "onnx")
    for key, path in models:
        if not path or not Path(path).is_file():
            problems.add(f"config.perception.onnx.{key}={path!r}: model file not found")
    if "precomputed" not in (masks, features):
        return
    folder = Path(p.precomputed.path)
    if not str(p.precomputed.path) or not folder.is_dir():
        problems.add(f"config.perception.precomputed.path={str(p.precomputed.path)!r}: folder "
                     f"not found")
        return
    registry = prompt_registry(run.config)
    hw = (train_scene.height, train_scene.width)
    n = train_scene.num_frames
    decoded = set(np.linspace(0, n - 1, min(n, MASK_DECODE_SAMPLE)).round().astype(int).tolist())
    feature_shapes: dict[tuple, list[str]] = {}
    for i, name in enumerate(train_scene.names):
        if masks == "precomputed":
            try:
                if i in decoded:  # everything, ids in the PNG against the JSON included
                    read_frame_labels(folder, name, registry, hw)
                else:
                    _mask_files_problem(frame_paths(folder, name), name, registry, hw, problems)
            except (ValueError, FileNotFoundError) as e:
                problems.add_error(e)
        if features == "precomputed":
            path = frame_paths(folder, name)["features"]
            try:
                feat = np.load(path, mmap_mode="r", allow_pickle=False)
            except FileNotFoundError:
                problems.add(f"{path}: feature file missing for frame {name!r}")
                continue
            except ValueError as e:
                problems.add(f"{path}: not a NumPy array file ({e})")
                continue
            if feat.ndim != 3 or feat.dtype.kind != "f":
                problems.add(f"{path}: features must be float [h, w, c], got {feat.dtype} "
                             f"{feat.shape}")
            feature_shapes.setdefault(tuple(feat.shape), []).append(name)
    if len(feature_shapes) > 1:
        common = max(feature_shapes, key=lambda s: len(feature_shapes[s]))
        for shape, names in feature_shapes.items():
            if shape != common:
                problems.add(f"{folder}: features of frames {names[:5]} are {list(shape)} but "
                             f"the others are {list(common)}; every feature map needs one shape")

