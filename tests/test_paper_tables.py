"""experiments/paper_tables.py on fake benchmark workdirs (metrics.json written here)."""

import json
import sys
from pathlib import Path

import pytest

from tests.conftest import load_experiment

pt = load_experiment("paper_tables")

# per run: (pq_s, miou, mcov) at seed 0; seed 1 adds 2 to each
FAKE = {"ours": (60, 70, 65), "tracking": (50, 66, 55), "linear_assignment": (40, 65, 30),
        "contrastive": (25, 60, 45), "gt_boxes": (55, 61, 62),
        "no_correction": (58, 68, 64), "no_propagation": (57, 71, 63),  # one > both in mIoU
        "neither": (50, 66, 60)}


def _write(root: Path, runs=FAKE, seeds=(0, 1), scene="room"):
    for run, (pq, miou, mcov) in runs.items():
        for seed in seeds:
            d = pt.workdir(root, "honest", run, scene, seed) / "eval"
            d.mkdir(parents=True)
            off = 2.0 * seed
            (d / "metrics.json").write_text(json.dumps(
                {"protocol": "panoptic_lifting", "association_method": run, "pq_s": pq + off,
                 "miou": miou + off, "mcov": mcov + off, "mwcov": 70.0, "macc": 80.0}))


def test_tables_and_orderings(tmp_path, capsys):
    _write(tmp_path)
    assert pt.main(["--root", str(tmp_path), "--seeds", "0,1", "--scenes", "room",
                    "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    room = res["table"]["room"]
    assert room["ours"]["summary"]["pq_s"]["mean"] == pytest.approx(61.0)
    assert room["ours"]["summary"]["pq_s"]["std"] == pytest.approx(2 ** 0.5)  # sample std
    order = res["orderings"]["room"]
    assert order["mcov: graph > tracking > linear_assignment"]["holds"] is True
    assert order["pq_s: ours > linear_assignment, contrastive"]["holds"] is True
    mi = order["miou: both > one > neither"]
    assert mi["holds"] is False and "ours 71.00 <= no_propagation 72.00" in mi["note"]
    assert res["missing"] == []
    md = (tmp_path / "honest" / "paper_tables.md").read_text()
    assert "GT boxes (REFERENCE" in md and "| no | no | 67.0 ± 1.4 (66.0, 68.0)" in md


def test_missing_runs_are_named_not_guessed(tmp_path, capsys):
    runs = {k: v for k, v in FAKE.items() if k != "tracking"}
    _write(tmp_path, runs, seeds=(0,))
    assert pt.main(["--root", str(tmp_path), "--seeds", "0", "--scenes", "room",
                    "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    mc = res["orderings"]["room"]["mcov: graph > tracking > linear_assignment"]
    assert mc["holds"] is None and "tracking missing" in mc["note"]
    assert any("variants/tracking/honest/room_s0" in m for m in res["missing"])


def test_chain_ties_do_not_hold():
    runs = {r: {"summary": {"mcov": {"mean": v}}} for r, v in
            (("ours", 50.0), ("tracking", 50.0), ("linear_assignment", 10.0))}
    assert pt._chain(runs, ["ours", "tracking", "linear_assignment"], "mcov")["holds"] is False


def test_bad_metrics_file_is_named(tmp_path):
    d = pt.workdir(tmp_path, "honest", "ours", "room", 0) / "eval"
    d.mkdir(parents=True)
    (d / "metrics.json").write_text("{not json")
    with pytest.raises(ValueError, match="metrics.json"):
        pt.read_metrics(d.parent)


def test_run_calls_benchmark_run_one_per_variant(tmp_path, monkeypatch, capsys):
    calls = []

    def fake_run_one(scene, seed, world, root, extra):
        calls.append((scene, seed, world, root, extra))
        return root / world / f"{scene}_s{seed}"

    monkeypatch.setattr(pt.bq, "run_one", fake_run_one)
    assert pt.main(["--root", str(tmp_path), "--seeds", "1", "--scenes", "room", "--run",
                    "--variants", "ours,neither"]) == 0
    assert calls == [
        ("room", 1, "honest", tmp_path, []),
        ("room", 1, "honest", tmp_path / "variants" / "neither",
         ["--config.association.class_vote=False", "--config.field.feature_propagation=False"]),
    ]
    # where run_one writes is where the tables read
    assert pt.workdir(tmp_path, "honest", "neither", "room", 1) == \
        fake_run_one("room", 1, "honest", tmp_path / "variants" / "neither", [])
    assert "Missing runs (8)" in capsys.readouterr().out


def _finished_upstream(wdir: Path) -> None:
    for stage in pt.SHARED_STAGES:
        (wdir / stage).mkdir(parents=True)
        (wdir / stage / "out.npz").write_bytes(stage.encode())
        (wdir / stage / "stage.json").write_text("{}")
    (wdir / "scene_norm.json").write_text("{}")


def test_variants_start_from_ours_stage1_and_perception(tmp_path, monkeypatch):
    seen = []

    def fake_run_one(scene, seed, world, root, extra):
        wdir = root / world / f"{scene}_s{seed}"
        seen.append({s: (wdir / s / "out.npz").read_bytes() for s in pt.SHARED_STAGES
                     if (wdir / s / "out.npz").is_file()})
        return wdir

    monkeypatch.setattr(pt.bq, "run_one", fake_run_one)
    ours = pt.workdir(tmp_path, "honest", "ours", "room", 0)
    _finished_upstream(ours)
    assert pt.main(["--root", str(tmp_path), "--seeds", "0", "--scenes", "room", "--run",
                    "--variants", "tracking,ours"]) == 0
    assert seen == [{"stage1": b"stage1", "perception": b"perception"}] * 2  # ours ran first
    linked = pt.workdir(tmp_path, "honest", "tracking", "room", 0)
    assert (linked / "stage1" / "out.npz").stat().st_ino == (ours / "stage1" / "out.npz").stat().st_ino
    assert (linked / "perception" / "stage.json").is_file() and (linked / "scene_norm.json").is_file()


def test_unfinished_or_started_workdirs_are_not_shared(tmp_path):
    ours, variant = tmp_path / "ours", tmp_path / "variant"
    _finished_upstream(ours)
    (ours / "perception" / "stage.json").unlink()  # ours' perception did not finish
    assert pt.share_upstream(ours, variant) is False and not variant.exists()
    (ours / "perception" / "stage.json").write_text("{}")
    (variant / "stage1").mkdir(parents=True)  # the variant trained its own stage 1 already
    assert pt.share_upstream(ours, variant) is False
    assert not (variant / "perception").exists()
