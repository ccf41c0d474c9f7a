"""experiments/reconstruct_many.py: scene lists, shards, failures, resume, aggregated table."""

import json
import re
import sys
from pathlib import Path

import pytest

from panrecon_jax.workdir import read_json, write_json
from tests.conftest import REPO, load_experiment

many = load_experiment("reconstruct_many")


class FakeRunner:
    """Stands in for one reconstruct.py process: writes eval/metrics.json and the eval marker
    (metrics from the scene name), or fails for scenes named 'bad*'."""

    def __init__(self):
        self.calls = []

    def __call__(self, cmd, log):
        workdir = Path(next(a for a in cmd if a.startswith("--workdir="))[len("--workdir="):])
        scene = workdir.name
        self.calls.append((scene, cmd))
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text(f"ran {cmd}\n")
        if scene.startswith("bad"):
            return 3
        n = int(re.sub(r"\D", "", scene) or 0)
        write_json(workdir / "eval" / "metrics.json",
                   {"protocol": "panoptic_lifting", "pq_s": 50.0 + n, "miou": 60.0 + 2 * n,
                    **({"chamfer_l1_cm": 2.0} if n == 1 else {})})
        write_json(workdir / "eval" / "timings.json", {"stage1": 5.0, "total": 10.0 + n})
        write_json(workdir / "eval" / "stage.json", {"seconds": 1.0})
        return 0


def test_scene_list_shards_and_parsing(tmp_path):
    listing = tmp_path / "scenes.txt"
    listing.write_text("# val split\nscene0011_00\n\nscene0015_00  # kitchen\nscene0019_00\n")
    assert many.parse_scenes(f"@{listing}") == ["scene0011_00", "scene0015_00", "scene0019_00"]
    assert many.parse_scenes(" a, b ,c,") == ["a", "b", "c"]
    scenes = [f"s{i}" for i in range(7)]
    shards = [scenes[i::3] for i in (many.parse_shard(f"{i}/3")[0] for i in range(3))]
    assert sorted(sum(shards, [])) == sorted(scenes) and shards[1] == ["s1", "s4"]
    for bad, msg in (("3/3", "0 <= i < n"), ("1-3", "i/n")):
        with pytest.raises(SystemExit, match=msg):
            many.parse_shard(bad)
    with pytest.raises(SystemExit, match="twice"):
        many.parse_scenes("a,b,a")
    with pytest.raises(SystemExit, match="no '/'"):
        many.parse_scenes("a/b")
    with pytest.raises(SystemExit, match="cannot read"):
        many.parse_scenes(f"@{tmp_path / 'missing.txt'}")


def test_scene_goes_to_the_config_argument_or_the_scene_key(tmp_path):
    run = FakeRunner()
    assert many.main(["--config", "configs/scannet.py", "--scenes", "scene0011_00",
                      "--workdir-root", str(tmp_path / "a"), "--config.data.path=/x"],
                     runner=run) == 0
    cmd = run.calls[0][1]
    assert f"--config={REPO / 'configs/scannet.py'}:scene0011_00" in cmd
    assert "--config.data.path=/x" in cmd
    assert many.main(["--config", "configs/smoke.py", "--scenes", "1", "--scene-key", "seed",
                      "--workdir-root", str(tmp_path / "b")], runner=run) == 0
    cmd = run.calls[1][1]
    assert f"--config={REPO / 'configs/smoke.py'}" in cmd and "--config.seed=1" in cmd
    assert "--config.export.scannet_scene=1" in cmd
    with pytest.raises(SystemExit, match="without ':arg'"):
        many.main(["--config", "configs/scannet.py:x", "--scenes", "a"], runner=run)
    with pytest.raises(SystemExit, match="unknown arguments"):
        many.main(["--config", "configs/smoke.py", "--scenes", "a", "--oops"], runner=run)


def test_failure_does_not_stop_the_others_and_a_rerun_resumes(tmp_path, capsys):
    root = tmp_path / "root"
    args = ["--config", "configs/smoke.py", "--scenes", "s0,bad,s1,s2", "--scene-key", "seed",
            "--workdir-root", str(root)]
    run = FakeRunner()
    assert many.main(args, runner=run) == 1  # one failed: non-zero exit
    assert [s for s, _ in run.calls] == ["s0", "bad", "s1", "s2"]
    out = capsys.readouterr().out
    assert "bad: FAILED (exit status 3)" in out and "1 of 4 scenes failed: bad" in out
    summary = read_json(root / "summary.json")
    assert summary["failed"] == ["bad"] and summary["mean_over"] == 3
    assert summary["mean"]["pq_s"] == pytest.approx(51.0)  # (50 + 51 + 52) / 3
    assert summary["mean"]["chamfer_l1_cm"] == pytest.approx(2.0)  # only s1 has it
    assert summary["scenes"]["s2"]["metrics"]["miou"] == 64.0
    assert "protocol" not in summary["scenes"]["s0"]["metrics"]  # numbers only
    table = (root / "summary.md").read_text()
    assert "| s1 | done | 51.00 | 62.00 | 2.00 | 11.00 |" in table
    assert "| bad | failed |  |  |  |  |" in table
    assert "| **mean** (3 scenes) | | 51.00 | 62.00 | 2.00 | 11.00 |" in table
    # re-run: finished scenes are skipped by their eval marker, the failed one runs again
    run2 = FakeRunner()
    assert many.main(args, runner=run2) == 1
    assert [s for s, _ in run2.calls] == ["bad"]
    assert "s0: done (eval/stage.json), skipped" in capsys.readouterr().out


def test_shards_share_one_root_and_the_summary_covers_all_done_scenes(tmp_path):
    root = tmp_path / "root"
    base = ["--config", "configs/smoke.py", "--scenes", "s0,s1,s2", "--scene-key", "seed",
            "--workdir-root", str(root)]
    run = FakeRunner()
    assert many.main(base + ["--shard", "1/2"], runner=run) == 0
    assert [s for s, _ in run.calls] == ["s1"]
    assert read_json(root / "summary.json")["scenes"]["s0"]["status"] == "not done"
    assert many.main(base + ["--shard", "0/2"], runner=run) == 0
    assert [s for s, _ in run.calls] == ["s1", "s0", "s2"]
    many.main(base + ["--aggregate-only"], runner=run)
    summary = read_json(root / "summary.json")
    assert summary["mean_over"] == 3 and summary["mean"]["pq_s"] == pytest.approx(51.0)


def test_stop_after_decides_which_marker_means_done(tmp_path):
    root = tmp_path / "root"
    write_json(root / "s0" / "stage1" / "stage.json", {})
    run = FakeRunner()
    args = ["--config", "configs/smoke.py", "--scenes", "s0", "--scene-key", "seed",
            "--workdir-root", str(root)]
    assert many.main(args + ["--config.pipeline.stop_after=stage1"], runner=run) == 0
    assert run.calls == []  # stage 1 is all that was asked for, and it is done
    with pytest.raises(SystemExit, match="expected one of"):
        many.main(args + ["--config.pipeline.stop_after=stage3"], runner=run)


def test_each_scene_runs_in_its_own_process_with_its_log(tmp_path):
    """The real subprocess runner, with a small stand-in script for reconstruct.py."""
    script = tmp_path / "job.py"
    script.write_text(
        "import json, sys, pathlib\n"
        "args = dict(a.split('=', 1) for a in sys.argv[1:])\n"
        "w = pathlib.Path(args['--workdir'])\n"
        "print('scene seed', args['--config.seed'])\n"
        "if args['--config.seed'] == 'bad': sys.exit('this scene breaks')\n"
        "(w / 'eval').mkdir(parents=True)\n"
        "(w / 'eval' / 'metrics.json').write_text(json.dumps({'pq_s': 40.0}))\n"
        "(w / 'eval' / 'stage.json').write_text('{}')\n")
    root = tmp_path / "root"
    rc = many.main(["--config", "configs/smoke.py", "--scenes", "bad,ok", "--scene-key", "seed",
                    "--workdir-root", str(root), "--script", str(script)])
    assert rc == 1
    assert "this scene breaks" in (root / "bad" / "reconstruct.log").read_text()
    assert "scene seed ok" in (root / "ok" / "reconstruct.log").read_text()
    summary = json.loads((root / "summary.json").read_text())
    assert summary["scenes"]["ok"]["status"] == "done" and summary["mean"]["pq_s"] == 40.0
    assert sys.executable in (root / "ok" / "reconstruct.log").read_text()
