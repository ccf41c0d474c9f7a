"""Bad input is caught before any training step, named, in one error (panrecon_jax/validate.py).

Each test writes a tiny 7-Scenes folder (8 frames of 24x32 looking at planes 2-2.7 m away),
precomputed masks for its training frames, breaks one thing and checks the message.
"""

from __future__ import annotations

import os
import subprocess
import sys

import cv2
import ml_collections
import numpy as np
import pytest

from panrecon_jax import pipeline, validate
from panrecon_jax.config import load_config
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.readers import image_header
from panrecon_jax.data.scene import Scene
from panrecon_jax.data.sevenscenes import save_sevenscenes
from panrecon_jax.errors import UserInputError
from panrecon_jax.workdir import write_bytes, write_json, write_png
from panrecon_jax.workdir_lock import LOCK_NAME, WorkdirLock, WorkdirLocked

N, H, W = 8, 24, 32
CLASSES = ("wall|wall|stuff", "chair|chair|thing")
K = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def tiny_scene() -> Scene:
    c2w = np.stack([np.eye(4)] * N)
    c2w[:, 0, 3] = 0.05 * np.arange(N)
    depth = (2.0 + 0.1 * np.arange(N, dtype=np.float32))[:, None, None] * np.ones((N, H, W),
                                                                                   np.float32)
    rgb = np.random.default_rng(0).integers(0, 256, (N, H, W, 3), dtype=np.uint8)
    sem = np.ones((N, H, W), np.uint16)
    sem[:, 8:16, 8:16] = 2
    inst = np.where(sem == 2, 3, 0).astype(np.uint16)
    return Scene(rgb=rgb, depth=depth, K=K, c2w=c2w, names=[f"frame-{i:06d}" for i in range(N)],
                 classes=ClassRegistry.from_specs(CLASSES), semantic=sem, instance=inst)


def write_masks(folder, names, hw=(H, W)) -> None:
    """Precomputed masks: one chair instance (id 5) per frame, wall elsewhere."""
    for name in names:
        inst = np.zeros(hw, np.uint16)
        inst[8:16, 8:16] = 5
        write_png(folder / f"{name}.instance.png", inst)
        write_json(folder / f"{name}.json", {"instances": [{"id": 5, "class": "chair",
                                                           "score": 0.9}]})


@pytest.fixture
def setup(tmp_path):
    """(scene folder, masks folder, config) of a sound run; each test breaks one thing."""
    folder, masks = tmp_path / "scene", tmp_path / "masks"
    save_sevenscenes(tiny_scene(), folder, color_format="jpg")
    write_masks(masks, [f"frame-{i:06d}" for i in range(N) if i % 4 != 2])  # test_every 4
    config = load_config(f"{REPO}/configs/base.py", {
        "data.source": "sevenscenes", "data.path": str(folder), "data.classes": CLASSES,
        "data.test_every": 4, "perception.masks.backend": "precomputed",
        "perception.precomputed.path": str(masks), "perception.features.backend": "none",
        "workdir": str(tmp_path / "run")})
    return folder, masks, config


def check(config) -> tuple[str, list[str]]:
    """(the error text, '' if none; the log lines) of validating a run of `config`."""
    logs: list[str] = []
    try:
        pipeline.checked_run(config, log=logs.append)
    except UserInputError as e:
        return str(e), logs
    return "", logs


def test_the_sound_fixture_passes(setup):
    err, logs = check(setup[2])
    assert err == "" and not any("note" in line for line in logs)


# ---- depth ------------------------------------------------------------------------------
def test_8bit_depth_png_is_named(setup):
    folder, _, config = setup
    write_png(folder / "frame-000003.depth.png", np.full((H, W), 200, np.uint8))
    err, _ = check(config)
    assert "frame-000003.depth.png" in err and "8-bit" in err and "16-bit" in err


@pytest.mark.parametrize("scale,match", [(1e5, "below 0.1 m"), (10.0, "above 20 m")])
def test_a_wrong_depth_scale_is_named(setup, scale, match):
    config = setup[2]
    config.data.depth_scale = scale
    err, _ = check(config)
    assert match in err and "depth" in err


def test_all_zero_depth_is_an_error(setup):
    folder, _, config = setup
    for i in range(N):
        write_png(folder / f"frame-{i:06d}.depth.png", np.zeros((H, W), np.uint16))
    assert "no valid depth" in check(config)[0]


def test_depth_frames_of_different_sizes(setup):
    folder, _, config = setup
    write_png(folder / "frame-000005.depth.png", np.full((H + 2, W), 2000, np.uint16))
    err, _ = check(config)
    assert "frame-000005.depth.png" in err
    assert f"{W}x{H + 2}" in err or f"shape {(H + 2, W)}, expected {(H, W)}" in err


def test_colour_of_another_aspect_ratio_is_an_error(setup):
    folder, _, config = setup
    write_bytes(folder / "frame-000001.color.jpg",
                cv2.imencode(".jpg", np.zeros((H, 2 * W, 3), np.uint8))[1].tobytes())
    err, _ = check(config)
    assert "frame-000001.color.jpg" in err and "aspect" in err


def test_colour_of_the_same_aspect_is_resized_and_said(setup):
    folder, _, config = setup
    for i in range(N):
        write_bytes(folder / f"frame-{i:06d}.color.jpg",
                    cv2.imencode(".jpg", np.zeros((2 * H, 2 * W, 3), np.uint8))[1].tobytes())
    err, logs = check(config)
    assert err == ""
    assert any("resized" in line and "K" in line for line in logs)


# ---- files ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["frame-000002.color.jpg", "frame-000006.depth.png"])
def test_truncated_image_files_are_named(setup, name):
    folder, _, config = setup
    data = (folder / name).read_bytes()
    write_bytes(folder / name, data[: len(data) * 2 // 3])
    assert not image_header(folder / name).complete
    err, _ = check(config)
    assert name in err and "truncated" in err


def test_an_undecodable_image_is_named(setup):
    folder, _, config = setup
    write_bytes(folder / "frame-000004.color.jpg", b"this is not an image" * 20)
    err, _ = check(config)
    assert "frame-000004.color.jpg" in err and "corrupt" in err


@pytest.mark.parametrize("suffix", ["pose.txt", "color.jpg", "depth.png"])
def test_a_missing_frame_file_is_named(setup, suffix):
    folder, _, config = setup
    (folder / f"frame-000003.{suffix}").unlink()
    err, _ = check(config)
    assert "frame-000003" in err and ("lack" in err or "not found" in err or "no frame" in err)


def test_every_bad_pose_file_is_named_in_one_error(setup):
    folder, _, config = setup
    write_bytes(folder / "frame-000001.pose.txt", b"1 0 0\n0 1 0\n0 0 1\n")
    write_bytes(folder / "frame-000002.pose.txt", b"1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\n")
    err, _ = check(config)
    assert "frame-000001.pose.txt" in err and "16 numbers, found 9" in err
    assert "frame-000002.pose.txt" in err and "not a number" in err


def test_a_non_rigid_pose_is_named(setup):
    folder, _, config = setup
    write_bytes(folder / "frame-000004.pose.txt", b"2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    err, _ = check(config)
    assert "not rigid" in err and "frame-000004" in err


@pytest.mark.parametrize("text,match", [(b"30 0 15.5\n0 30 11.5\n", "9 numbers, found 6"),
                                        (b"0 0 15.5\n0 30 11.5\n0 0 1\n", "not invertible")])
def test_bad_intrinsics_are_named(setup, text, match):
    folder, _, config = setup
    write_bytes(folder / "camera-intrinsics.txt", text)
    assert match in check(config)[0]


def test_too_few_frames_after_the_split(setup):
    config = setup[2]
    config.data.test_every = 1
    err, _ = check(config)
    assert "0 training frames" in err and "test_every" in err


# ---- labels and masks -------------------------------------------------------------------
def test_masks_of_the_wrong_size_are_named(setup):
    _, masks, config = setup
    write_masks(masks, ["frame-000001"], hw=(H // 2, W // 2))
    err, _ = check(config)
    assert "frame-000001.instance.png" in err and f"frame is {W}x{H}" in err


def test_mask_ids_missing_from_the_json_are_named(setup):
    _, masks, config = setup
    inst = np.zeros((H, W), np.uint16)
    inst[:4, :4] = 9
    write_png(masks / "frame-000003.instance.png", inst)
    err, _ = check(config)
    assert "frame-000003.instance.png" in err and "[9]" in err and "not listed" in err


def test_a_mask_class_not_in_the_prompt_list_is_named_with_the_list(setup):
    _, masks, config = setup
    write_json(masks / "frame-000000.json", {"instances": [{"id": 5, "class": "giraffe",
                                                            "score": 0.5}]})
    err, _ = check(config)
    assert "frame-000000.json" in err and "'giraffe'" in err and "['wall', 'chair']" in err


def test_masks_outside_the_decoded_sample_are_checked_by_header_and_json(setup, monkeypatch):
    _, masks, config = setup
    monkeypatch.setattr(validate, "MASK_DECODE_SAMPLE", 1)  # decodes frame 0 only
    write_masks(masks, ["frame-000001"], hw=(H // 2, W // 2))
    write_json(masks / "frame-000003.json", {"instances": [{"id": 5, "class": "giraffe",
                                                            "score": 0.5}]})
    (masks / "frame-000005.json").unlink()
    data = (masks / "frame-000007.instance.png").read_bytes()
    write_bytes(masks / "frame-000007.instance.png", data[:-20])
    err, _ = check(config)
    assert f"frame-000001.instance.png: instance map is {W // 2}x{H // 2}" in err
    assert "frame-000003.json" in err and "'giraffe'" in err
    assert "frame-000005.json: missing" in err
    assert "frame-000007.instance.png: truncated" in err


def test_label_pngs_of_the_wrong_size_are_named(setup):
    folder, _, config = setup
    write_png(folder / "frame-000007.semantic.png", np.ones((H, 2 * W), np.uint16))
    err, _ = check(config)
    assert "frame-000007.semantic.png" in err and "label image" in err


def test_masks_are_checked_before_stage1_trains(setup):
    _, masks, config = setup
    (masks / "frame-000001.json").unlink()
    with pytest.raises(UserInputError, match="frame-000001.json"):
        pipeline.run(config, log=lambda s: None)
    assert not (pipeline.workdir_of(config) / "stage1").exists()


# ---- config -----------------------------------------------------------------------------
@pytest.mark.parametrize("key,value", [
    ("perception.masks.backend", "sam"), ("perception.features.backend", "dino"),
    ("association.method", "graph_cut"), ("data.source", "kinectfusion"), ("eval.protocol", "coco"),
    ("eval.render", "mesh"), ("field.background", "sky_box"), ("field.sdf_init", "box"),
    ("association.clustering", "kmeans"), ("pipeline.stop_after", "stage3")])
def test_an_unknown_name_lists_the_allowed_names(setup, key, value):
    config = setup[2]
    node = config
    for part in key.split(".")[:-1]:
        node = node[part]
    node[key.split(".")[-1]] = value
    err, _ = check(config)
    assert f"config.{key}={value!r} is not one of [" in err


@pytest.mark.parametrize("key,value,expect", [
    ("export.min_segment_share", 1.0, "min_segment_share=1.0: expected a share"),
    ("export.min_segment_share", -0.1, "min_segment_share=-0.1: expected a share"),
    ("pipeline.profile_steps", 0, "profile_steps must be >= 1"),
    ("field.grad_samples", -1, "field.grad_samples=-1: expected a count of samples"),
    ("export.trace_start_voxels", -2.0, "trace_start_voxels=-2.0: expected >= 0"),
    ("export.trace_step_voxels", -0.5, "trace_step_voxels=-0.5: expected >= 0"),
    ("field.sky_layers", -1, "config.field.sky_layers=-1, field.sky_hidden=64: expected"),
    ("field.sky_hidden", 0, "field.sky_hidden=0: expected sky_layers >= 0"),
    ("association.mask_band_cells", -1.0, "mask_band_cells=-1.0: expected mesh cells"),
    ("pipeline.compile_cache_gib", 0.0, "compile_cache_gib=0.0: expected a size > 0 GiB"),
    ("pipeline.compile_cache_min_s", -1.0, "compile_cache_min_s=-1.0: expected >= 0 seconds")])
def test_out_of_range_numbers_name_the_key(setup, key, value, expect):
    config = setup[2]
    group, name = key.split(".")
    config[group][name] = value
    err, _ = check(config)
    assert expect in err


def test_config_class_list_errors_name_each_entry(setup):
    config = setup[2]
    config.data.classes = ("chair|chair|thing|red", "wall|wall|stuf", "ok|ok|thing")
    err, _ = check(config)
    assert "config.data.classes[0] 'chair|chair|thing|red'" in err and "'red'" in err
    assert "config.data.classes[1]" in err and "thing or stuff" in err
    assert "classes[2]" not in err


def test_empty_class_list_and_a_string_for_a_list(setup):
    config = setup[2]
    config.data.classes = ()
    assert "config.data.classes is empty" in check(config)[0]
    with pytest.raises(TypeError, match="config.data.classes expects a tuple"):
        load_config(f"{REPO}/configs/base.py", {"data.classes": "chair|chair|thing"})
    as_dict = config.to_dict()  # a config file can still set a string where a list is expected
    as_dict["data"]["classes"] = "chair|chair|thing"
    err, _ = check(ml_collections.ConfigDict(as_dict))
    assert "config.data.classes must be a list (tuple), got the str 'chair|chair|thing'" in err


def test_an_unwritable_workdir_is_named(setup, tmp_path):
    config = setup[2]
    write_bytes(tmp_path / "a_file", b"x")
    config.workdir = str(tmp_path / "a_file" / "run")
    err, _ = check(config)
    assert "a_file/run is not writable" in err


def test_config_and_file_problems_come_in_one_error(setup):
    folder, masks, config = setup
    config.association.method = "magic"
    (folder / "frame-000005.pose.txt").unlink()
    err, _ = check(config)
    assert "association.method" in err and "frame-000005.pose.txt" in err
    assert err.splitlines()[0].endswith("2 problems found before any training step:")


# ---- workdir lock -----------------------------------------------------------------------
def test_a_second_run_on_a_workdir_refuses_with_the_holders_pid(tmp_path):
    code = ("import sys, time; from panrecon_jax.workdir_lock import WorkdirLock\n"
            f"lock = WorkdirLock({str(tmp_path)!r}, log=lambda s: None); lock.acquire()\n"
            "print('held', flush=True); time.sleep(30)")
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              cwd=REPO)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(WorkdirLocked, match=f"pid {holder.pid}"):
            WorkdirLock(tmp_path, log=lambda s: None).acquire()
    finally:
        holder.kill()
        holder.wait()
    # killed with SIGKILL: the kernel dropped its flock, so the next run takes the lock over
    logs: list[str] = []
    with WorkdirLock(tmp_path, log=logs.append):
        pass
    assert any("stale" in line and str(holder.pid) in line for line in logs)


def test_a_lock_file_naming_a_live_pid_but_held_by_no_one_is_stale(tmp_path):
    write_json(tmp_path / LOCK_NAME, {"pid": os.getppid(), "host": os.uname().nodename,
                                      "started": "then"})  # a live pid that holds no flock
    logs: list[str] = []
    with WorkdirLock(tmp_path, log=logs.append):
        assert f"{os.getpid()}" in (tmp_path / LOCK_NAME).read_text()
    assert any("stale" in line for line in logs) and not (tmp_path / LOCK_NAME).exists()


def test_a_stale_lock_is_taken_over_with_a_warning_and_released_on_exit(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    write_json(tmp_path / LOCK_NAME, {"pid": dead.pid, "host": os.uname().nodename,
                                      "started": "then"})
    logs: list[str] = []
    with WorkdirLock(tmp_path, log=logs.append):
        assert f"{os.getpid()}" in (tmp_path / LOCK_NAME).read_text()
        with pytest.raises(WorkdirLocked, match=f"pid {os.getpid()}"):
            WorkdirLock(tmp_path, log=logs.append).acquire()
    assert any("stale" in line and str(dead.pid) in line for line in logs)
    assert not (tmp_path / LOCK_NAME).exists()


# ---- the main job -----------------------------------------------------------------------
def test_reconstruct_prints_error_lines_without_a_traceback(tmp_path):
    cmd = [sys.executable, f"{REPO}/experiments/reconstruct.py",
           f"--config={REPO}/configs/smoke.py",
           f"--workdir={tmp_path / 'run'}", "--config.perception.masks.backend=sam",
           "--config.data.classes=('chair|chair|thing|red',)"]
    env = dict(os.environ, PANRECON_SYSTEM_MALLOC="1", JAX_PLATFORMS="cpu")
    env.pop("PANRECON_TRACEBACK", None)
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode != 0
    assert "Traceback" not in out.stderr
    lines = [line for line in out.stderr.splitlines() if line.startswith("error: ")]
    assert any("perception.masks.backend='sam'" in line for line in lines)
    assert any("config.data.classes[0]" in line for line in lines)
    verbose = subprocess.run(cmd + ["--verbose"], capture_output=True, text=True, env=env,
                             timeout=120)
    assert verbose.returncode != 0 and "Traceback" in verbose.stderr
