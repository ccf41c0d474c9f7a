"""The association stage's files in the run's workdir (docs/workdir.md), written atomically.

workdir/association/
  vertices.npz      vertex_instance, vertex_class [V], instance_class [N + 1], vertices, faces,
                    instance_parent [N + 1] (graph method: the id a split id came from)
  superpoints.npz   segment [V], superpoints [S, 3] m, node_instance [S]   (graph method)
  graph.npz         edge_a, edge_b, positive, negative [E]: the summed votes (graph method)
  scores.npz        instance_score float32 [frames, N + 1] of each frame's matched masks
  instance/00000.png   uint16 global instance ids of frame 0 (0 = none)
  semantic/00000.png   uint16 corrected semantic ids
  ignore/00000.png     uint8, 1 = dropped (unmatched) mask: no instance loss there
  instances.ply     the mesh coloured by 3D instance, with vertex properties instance, semantic
  meta.json         method, counts, timings;   done.json  written last (the stage is complete)
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh

from panrecon_jax import workdir as wd
from panrecon_jax.association.associate import AssociationResult
from panrecon_jax.data.classes import instance_palette
from panrecon_jax.streaming import LazySequence
from panrecon_jax.perception.labels import FrameLabels

STAGE = "association"
DONE = "done.json"


def stage_dir(workdir: str | os.PathLike) -> Path:
    return Path(workdir) / STAGE


def is_complete(workdir: str | os.PathLike) -> bool:
    return (stage_dir(workdir) / DONE).is_file()


def instance_mesh(result: AssociationResult) -> trimesh.Trimesh:
    """The mesh coloured by 3D instance (panrecon_jax.data.classes.instance_palette)."""
    colors = instance_palette(result.num_instances + 1)[result.vertex_instance]
    mesh = trimesh.Trimesh(result.vertices, result.faces, process=False,
                           vertex_colors=np.concatenate(
                               [colors, np.full((colors.shape[0], 1), 255, np.uint8)], 1))
    mesh.vertex_attributes["instance"] = result.vertex_instance.astype(np.int32)
    mesh.vertex_attributes["semantic"] = result.vertex_class.astype(np.int32)
    return mesh


def save_association(result: AssociationResult, workdir: str | os.PathLike) -> Path:
    """Write the result under workdir/association/ (done.json last); returns that folder."""
    out = stage_dir(workdir)
    out.mkdir(parents=True, exist_ok=True)
    (out / DONE).unlink(missing_ok=True)
    parent = {} if result.instance_parent is None else {"instance_parent": result.instance_parent}
    wd.save_npz(out / "vertices.npz", vertex_instance=result.vertex_instance,
                vertex_class=result.vertex_class, instance_class=result.instance_class,
                vertices=result.vertices, faces=result.faces, **parent)
    if result.segment is not None:
        wd.save_npz(out / "superpoints.npz", segment=result.segment,
                    superpoints=result.superpoints, node_instance=result.node_instance)
    if result.graph is not None:
        wd.save_npz(out / "graph.npz", **result.graph)
    n1 = result.num_instances + 1
    scores = np.zeros((len(result.associated), n1), np.float32)
    for f, (lab, ign) in enumerate(zip(result.associated, result.instance_ignore)):
        scores[f, :lab.instance_score.shape[0]] = lab.instance_score
        wd.write_png(out / "instance" / f"{f:05d}.png", lab.instance)
        wd.write_png(out / "semantic" / f"{f:05d}.png", lab.semantic)
        wd.write_png(out / "ignore" / f"{f:05d}.png", ign.astype(np.uint8))
    wd.save_npz(out / "scores.npz", instance_score=scores)
    wd.write_bytes(out / "instances.ply", instance_mesh(result).export(file_type="ply"))
    wd.write_json(out / "meta.json", {"method": result.method,
                                      "frames": len(result.associated),
                                      "instances": result.num_instances,
                                      "stats": result.stats})
    wd.write_json(out / DONE, {"frames": len(result.associated)})
    return out


MAPS = ("semantic", "instance", "ignore")  # the per-frame PNG folders of the stage


def _complete_stage(workdir: str | os.PathLike) -> Path:
    """The stage's folder; raises if its done.json is missing."""
    out = stage_dir(workdir)
    if not is_complete(workdir):
        raise FileNotFoundError(f"{out / DONE}: association stage is not complete "
                                "(run it, or it was interrupted)")
    return out


def _read_map(out: Path, what: str, f: int) -> np.ndarray:
    return wd.read_image(out / what / f"{f:05d}.png", unchanged=True)


def frame_maps(workdir: str | os.PathLike, what: str) -> LazySequence:
    """One kind of the stage's per-frame maps (MAPS; uint16 [H, W], ignore uint8), each read
    from its PNG when indexed: a reader of one kind decodes no other (stage 2's training
    frames read the semantic and instance maps as two lazy stacks)."""
    if what not in MAPS:
        raise ValueError(f"association maps are {MAPS}, got {what!r}")
    out = _complete_stage(workdir)
    return LazySequence(int(wd.read_json(out / "meta.json")["frames"]),
                        lambda f: _read_map(out, what, f))


def load_association(workdir: str | os.PathLike) -> AssociationResult:
    """Read a complete association stage back (raises if done.json is missing); the frames'
    labels and ignore masks are read when indexed (streaming.LazySequence)."""
    out = _complete_stage(workdir)
    meta = wd.read_json(out / "meta.json")
    v = wd.load_npz(out / "vertices.npz")
    scores = wd.load_npz(out / "scores.npz")["instance_score"]
    cls = v["instance_class"].astype(np.int32)
    if scores.shape != (int(meta["frames"]), cls.shape[0]):
        raise ValueError(f"{out / 'scores.npz'}: instance_score {scores.shape} does not match "
                         f"{meta['frames']} frames x {cls.shape[0]} ids")

    def frame_labels(f: int) -> FrameLabels:
        return FrameLabels(semantic=_read_map(out, "semantic", f),
                           instance=_read_map(out, "instance", f),
                           instance_class=cls, instance_score=scores[f])

    frames = int(meta["frames"])  # read on access: a long scene's frames are never all held
    associated = LazySequence(frames, frame_labels)
    ignore = LazySequence(frames, lambda f: _read_map(out, "ignore", f) > 0)
    sp = wd.load_npz(out / "superpoints.npz") if (out / "superpoints.npz").is_file() else None
    g = wd.load_npz(out / "graph.npz") if (out / "graph.npz").is_file() else None
    return AssociationResult(
        method=meta["method"], vertex_instance=v["vertex_instance"].astype(np.int32),
        vertex_class=v["vertex_class"].astype(np.int32), instance_class=cls,
        associated=associated, instance_ignore=ignore, vertices=v["vertices"],
        faces=v["faces"], segment=None if sp is None else sp["segment"],
        superpoints=None if sp is None else sp["superpoints"],
        node_instance=None if sp is None else sp["node_instance"], graph=g,
        stats=meta.get("stats", {}), instance_parent=v.get("instance_parent"))
