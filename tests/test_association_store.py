"""Association files in the workdir: round trip, done marker, PLY; the package imports no jax."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

import assoc_scenes as sc
from panrecon_jax.association import associate, is_complete, load_association, save_association
from panrecon_jax.association.store import frame_maps
from panrecon_jax.config import load_config

REPO = Path(__file__).resolve().parents[1]


def test_association_package_imports_no_jax():
    code = ("import sys; import panrecon_jax.association; "
            "bad = [m for m in sys.modules if m == 'jax' or m.startswith('jax.')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.mark.parametrize("method", ["graph", "tracking"])
def test_save_and_load_round_trip(tmp_path, method):
    cfg = load_config(str(REPO / "configs" / "smoke.py")).association
    cfg.method = method
    mesh, K, c2w, depth, _, labels = sc.chair_beside_table(6)
    res = associate(mesh, K, c2w, depth, labels, sc.CLASSES, cfg)
    assert not is_complete(tmp_path)
    with pytest.raises(FileNotFoundError, match="done.json"):
        load_association(tmp_path)
    with pytest.raises(FileNotFoundError, match="done.json"):
        frame_maps(tmp_path, "semantic")
    out = save_association(res, tmp_path)
    assert is_complete(tmp_path)
    back = load_association(tmp_path)
    assert back.method == method
    for name in ("vertex_instance", "vertex_class", "instance_class", "vertices", "faces"):
        np.testing.assert_array_equal(getattr(back, name), getattr(res, name))
    for a, b, ia, ib in zip(back.associated, res.associated, back.instance_ignore,
                            res.instance_ignore):
        np.testing.assert_array_equal(a.instance, b.instance)
        np.testing.assert_array_equal(a.semantic, b.semantic)
        np.testing.assert_array_equal(a.instance_score, b.instance_score)
        np.testing.assert_array_equal(ia, ib)
    for kind in ("semantic", "instance"):  # one kind of map, read by itself (stage 2)
        maps = frame_maps(tmp_path, kind)
        assert len(maps) == len(res.associated)
        for got, want in zip(maps, res.associated):
            np.testing.assert_array_equal(got, getattr(want, kind))
    with pytest.raises(ValueError, match="association maps are"):
        frame_maps(tmp_path, "depth")
    assert (back.segment is None) == (method == "tracking")
    if method == "graph":
        np.testing.assert_array_equal(back.graph["positive"], res.graph["positive"])
        np.testing.assert_array_equal(back.node_instance, res.node_instance)
    ply = trimesh.load(out / "instances.ply", process=False)
    assert len(ply.vertices) == len(mesh.vertices)
    colours = ply.visual.vertex_colors[:, :3]
    ids = res.vertex_instance
    assert (colours[ids == 0] == 0).all() and (colours[ids > 0].sum(1) > 0).all()
