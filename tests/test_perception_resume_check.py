"""Perception resume: a damaged file of a frame whose JSON exists is found and recomputed."""

from __future__ import annotations

import numpy as np
import pytest

from panrecon_jax.perception.stage import load_perception, run_perception
from panrecon_jax.workdir import write_png
from perception_toy import count_mask_calls, toy_config, toy_scene


def test_resume_recomputes_frames_whose_files_are_damaged(tmp_path, monkeypatch):
    config = toy_config()
    scene = toy_scene(config)
    calls: list[int] = []
    run_perception(scene, config, tmp_path / "clean")
    clean, clean_feats = load_perception(tmp_path / "clean")

    work = tmp_path / "work"
    count_mask_calls(monkeypatch, calls, fail_at=4)
    with pytest.raises(KeyboardInterrupt):
        run_perception(scene, config, work)
    assert calls == [0, 1, 2, 3]
    out = work / "perception"
    # frame 0: truncated instance PNG; 1: a bit flipped inside the semantic PNG's pixel data;
    # 2: an instance PNG of the wrong size; 3: an id in the PNG the JSON does not list
    data = (out / "frame000.instance.png").read_bytes()
    (out / "frame000.instance.png").write_bytes(data[:len(data) // 2])
    data = bytearray((out / "frame001.semantic.png").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (out / "frame001.semantic.png").write_bytes(bytes(data))
    write_png(out / "frame002.instance.png", np.zeros((60, 80), np.uint16))
    write_png(out / "frame003.instance.png", np.full((120, 160), 99, np.uint16))

    calls.clear()
    count_mask_calls(monkeypatch, calls)
    run_perception(scene, config, work)
    assert calls == [0, 1, 2, 3, 4, 5]  # the four damaged frames and the two never done
    again, feats = load_perception(work)
    for a, b in zip(clean, again):
        for field in ("semantic", "instance", "instance_class", "instance_score"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    np.testing.assert_array_equal(clean_feats, feats)


def test_resume_trusts_intact_frames(tmp_path, monkeypatch):
    config = toy_config()
    scene = toy_scene(config)
    calls: list[int] = []
    count_mask_calls(monkeypatch, calls, fail_at=3)
    with pytest.raises(KeyboardInterrupt):
        run_perception(scene, config, tmp_path)
    (tmp_path / "perception" / "raw_features" / "frame001.npy").write_bytes(b"\x93NUMPY")
    calls.clear()
    count_mask_calls(monkeypatch, calls)
    run_perception(scene, config, tmp_path)
    assert calls == [1, 3, 4, 5]  # frame 1's raw features were damaged; 0 and 2 are intact
