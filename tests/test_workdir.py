"""Atomic workdir writes: a failed write leaves the old file and no temporary behind."""

import numpy as np
import pytest

from panrecon_jax import workdir


def test_failed_write_keeps_the_previous_file(tmp_path):
    target = tmp_path / "a.json"
    workdir.write_json(target, {"x": 1})
    with pytest.raises(RuntimeError):
        with workdir.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert workdir.read_json(target) == {"x": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


def test_uint16_png_round_trips_large_ids(tmp_path):
    labels = np.array([[0, 1, 999], [65535, 4000, 7]], np.uint16)
    workdir.write_png(tmp_path / "l.png", labels)
    back = workdir.read_image(tmp_path / "l.png", unchanged=True)
    assert back.dtype == np.uint16 and np.array_equal(back, labels)


def test_rgb_png_keeps_channel_order(tmp_path):
    img = np.zeros((2, 2, 3), np.uint8)
    img[..., 0] = 255
    workdir.write_png(tmp_path / "c.png", img)
    assert np.array_equal(workdir.read_image(tmp_path / "c.png"), img)


def test_jsonl_skips_a_torn_last_line(tmp_path):
    p = tmp_path / "m.jsonl"
    workdir.append_jsonl(p, {"step": 1})
    with open(p, "a") as f:
        f.write('{"step": 2, "lo')
    assert workdir.read_jsonl(p) == [{"step": 1}]


def test_missing_and_corrupt_files_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.png"):
        workdir.read_image(tmp_path / "nope.png")
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="bad.png"):
        workdir.read_image(tmp_path / "bad.png")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="bad.json"):
        workdir.read_json(tmp_path / "bad.json")


def test_atomic_writes_get_the_mode_of_an_ordinary_new_file(tmp_path):
    """mkstemp's 0600 would hide a shared workdir's outputs from the group (umask applies)."""
    import os

    from panrecon_jax import workdir as wd

    wd.write_json(tmp_path / "a.json", {"x": 1})
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    assert os.stat(tmp_path / "a.json").st_mode & 0o777 == plain.stat().st_mode & 0o777
