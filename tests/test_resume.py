"""Kill at any moment, resume to the same result: checkpoints, damage, NaN stop, full disk."""

import errno
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from panrecon_jax import pipeline, workdir
from panrecon_jax.config import load_config
from panrecon_jax.train import loop, step as step_mod
from panrecon_jax.train.batcher import sample_batch
from tests.conftest import REPO, load_experiment
from tests.test_train import box_room, fresh_state, make_config

STEPS = 8


@pytest.fixture(scope="module")
def room():
    return box_room()


def _run_config(**extra):
    """The module's run: STEPS steps, logs every 2, checkpoints every 3 (and not by time)."""
    return make_config(**{"train.steps": STEPS, "train.log_every": 2, "train.ckpt_every": 3,
                          "train.ckpt_every_s": 0.0, **extra})


@pytest.fixture(scope="module")
def config():
    return _run_config()


@pytest.fixture(scope="module")
def whole(config, room, tmp_path_factory):
    """An uninterrupted run: its workdir and the bytes of its final checkpoint."""
    out = tmp_path_factory.mktemp("whole")
    loop.train(config, 1, *room, out, progress=False)
    return out, loop.checkpoint_files(out)[0].read_bytes()


def _final_bytes(stage_dir):
    files = loop.checkpoint_files(stage_dir)
    assert files and files[0].name == f"{STEPS:08d}.state.msgpack"
    return files[0].read_bytes()


def test_a_killed_run_resumes_to_the_same_bytes(config, room, whole, tmp_path):
    """Killed after step 5 (last checkpoint at step 3): steps 4-5 are redone, bit for bit,
    so params, Adam state, step and key of the final checkpoint equal an unbroken run's."""
    killed = _run_config(**{"train.debug_nan_at_step": 6})
    with pytest.raises(loop.NonFiniteLoss):  # the NaN hook as a kill in step 6
        loop.train(killed, 1, *room, tmp_path, progress=False)
    assert json.loads((tmp_path / loop.META).read_text())["step"] == 3
    lines = []
    loop.train(config, 1, *room, tmp_path, progress=False, log=lines.append)
    assert any("resuming at step 3" in line for line in lines)
    assert _final_bytes(tmp_path) == whole[1]
    steps = [r["step"] for r in workdir.read_jsonl(tmp_path / "metrics.jsonl")]
    assert steps == [2, 3, 4, 6, 8]  # the killed call's record of step 4 is not repeated


def test_batches_are_a_pure_function_of_seed_and_step(config, room, whole):
    """The step's key is fold_in(PRNGKey(seed), step): a restored state draws the same rays."""
    data, norm = room
    dev = data.to_device(norm)
    restored = loop.load_checkpoint(whole[0], fresh_state(config))
    fresh = fresh_state(config)
    key_of = lambda state, step: step_mod.host_batch_key(state.key, step)  # as the step draws
    a, ta = sample_batch(dev, key_of(restored, 5), 64)
    b, tb = sample_batch(dev, key_of(fresh, 5), 64)
    c, _ = sample_batch(dev, key_of(fresh, 6), 64)
    np.testing.assert_array_equal(a.origin, b.origin)
    np.testing.assert_array_equal(a.direction, b.direction)
    np.testing.assert_array_equal(ta["rgb"], tb["rgb"])
    assert not np.array_equal(a.direction, c.direction)


HOST = {"train.device_frames_gib": 0.0}  # the frames stay on the host: batches gathered there


def _host_config(**extra):
    return _run_config(**HOST, **extra)


def test_frames_kept_on_the_host_train_like_frames_on_the_device(room, tmp_path):
    """Host-gathered batches are the rays the in-step sampler draws: same losses, same state.

    Both runs take the gradient at every sample (field.grad_samples = 0): the two programs
    fuse differently, and a float-order tie in the top-k of the weights would pick another
    sample for a few rays, which is not what this compares."""
    every = {"field.grad_samples": 0}
    config = _run_config(**every)
    loop.train(config, 1, *room, tmp_path / "device", progress=False)
    lines = []
    loop.train(_host_config(**every), 1, *room, tmp_path / "host", progress=False,
               log=lines.append)
    assert any("stay on the host" in line for line in lines)
    host = workdir.read_jsonl(tmp_path / "host" / "metrics.jsonl")
    dev = workdir.read_jsonl(tmp_path / "device" / "metrics.jsonl")
    assert [r["step"] for r in host] == [r["step"] for r in dev]
    for a, b in zip(host, dev):
        for k in ("loss", "depth", "color", "sdf_near", "eikonal"):
            np.testing.assert_allclose(a[k], b[k], rtol=1e-5, err_msg=f"step {a['step']} {k}")
    a = loop.load_checkpoint(tmp_path / "host", fresh_state(config))
    b = loop.load_checkpoint(tmp_path / "device", fresh_state(config))
    # the two programs fuse differently (float order); other rays would move Adam's
    # normalised steps by ~lr = 1e-2, a thousand times this tolerance
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-3, atol=1e-5)


def test_a_killed_run_on_host_frames_resumes_to_the_same_bytes(room, tmp_path):
    """The host batcher keeps no position of its own: a resumed run draws the same rays."""
    whole_dir, killed_dir = tmp_path / "whole", tmp_path / "killed"
    loop.train(_host_config(), 1, *room, whole_dir, progress=False)
    with pytest.raises(loop.NonFiniteLoss):
        loop.train(_host_config(**{"train.debug_nan_at_step": 6}), 1, *room, killed_dir,
                   progress=False)
    loop.train(_host_config(), 1, *room, killed_dir, progress=False)
    assert _final_bytes(killed_dir) == _final_bytes(whole_dir)


def test_ckpt_every_s_checkpoints_between_step_checkpoints(room, tmp_path):
    over = {"train.steps": STEPS, "train.ckpt_every": 1000, "train.log_every": 1000}
    loop.train(make_config(**over, **{"train.ckpt_every_s": 1e-9}), 1, *room, tmp_path / "t",
               until_step=3, progress=False)
    assert [p.name[:8] for p in loop.checkpoint_files(tmp_path / "t")] == ["00000003",
                                                                           "00000002"]
    loop.train(make_config(**over, **{"train.ckpt_every_s": 0.0}), 1, *room, tmp_path / "s",
               until_step=3, progress=False)
    assert [p.name[:8] for p in loop.checkpoint_files(tmp_path / "s")] == ["00000003"]


def _truncate(path, frac=0.5):
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * frac)])


@pytest.mark.parametrize("damage", ["newest", "both", "newest_unrecorded"])
def test_a_damaged_checkpoint_is_detected_and_the_previous_one_used(config, room, whole,
                                                                    tmp_path, damage):
    loop.train(config, 1, *room, tmp_path, until_step=6, progress=False)  # keeps steps 3 and 6
    newest, previous = loop.checkpoint_files(tmp_path)
    if damage == "newest_unrecorded":  # killed between the checkpoint and its meta
        meta = json.loads((tmp_path / loop.META).read_text())
        del meta["sha256"][newest.name]
        (tmp_path / loop.META).write_text(json.dumps(meta))
    _truncate(newest)
    if damage == "both":
        blob = previous.read_bytes()  # same size, one bit flipped (a key bit: still msgpack)
        previous.write_bytes(blob[:-1] + bytes([blob[-1] ^ 1]))
    with pytest.raises(ValueError, match=f"{newest.name}.*damaged"):
        loop.load_params(config, 1, tmp_path)  # never a silent fall back to older params
    lines = []
    loop.train(config, 1, *room, tmp_path, progress=False, log=lines.append)
    text = "\n".join(lines)
    assert f"checkpoint {newest} is damaged" in text
    if damage == "both":
        assert "sha256 differs" in text and "starts over from step 0" in text
    else:
        assert f"resuming at step 3 from {previous}" in text
    assert _final_bytes(tmp_path) == whole[1]
    assert _damaged_files(tmp_path) == [f".{newest.name}.damaged"]  # "both": only the newest


def _damaged_files(stage_dir):
    return sorted(p.name for p in (stage_dir / "ckpt").glob(".*.damaged"))


def test_only_the_newest_damaged_checkpoint_is_kept(config, room, tmp_path):
    """Damage found by two resumes in a row leaves one .damaged file (the second one's)."""
    lines = []
    loop.train(config, 1, *room, tmp_path, until_step=6, progress=False)  # keeps steps 3 and 6
    _truncate(loop.checkpoint_files(tmp_path)[0])
    found = loop.load_newest_intact(tmp_path, fresh_state(config), log=lines.append)
    assert found[1].name == "00000003.state.msgpack"
    assert _damaged_files(tmp_path) == [".00000006.state.msgpack.damaged"]
    loop.train(config, 1, *room, tmp_path, until_step=7, progress=False)  # keeps 6 and 7
    _truncate(loop.checkpoint_files(tmp_path)[0])
    found = loop.load_newest_intact(tmp_path, fresh_state(config), log=lines.append)
    assert found[1].name == "00000006.state.msgpack"
    assert _damaged_files(tmp_path) == [".00000007.state.msgpack.damaged"]
    assert any("deleted the earlier damaged checkpoints ['.00000006.state.msgpack.damaged']"
               in line for line in lines)


def test_the_nan_hook_names_the_step_and_the_last_finite_checkpoint(room, tmp_path):
    cfg = make_config(**{"train.steps": STEPS, "train.log_every": 4, "train.ckpt_every": 2,
                         "train.ckpt_every_s": 0.0, "train.debug_nan_at_step": 5})
    ckpt = tmp_path / "ckpt" / "00000004.state.msgpack"
    with pytest.raises(loop.NonFiniteLoss, match=rf"stage 1: non-finite loss at step 5 .*the "
                       rf"last finite checkpoint, step 4, is kept in {ckpt}"):
        loop.train(cfg, 1, *room, tmp_path, progress=False)
    cfg.train.debug_nan_at_step = 1
    with pytest.raises(loop.NonFiniteLoss, match="at step 1 .*no checkpoint was written yet"):
        loop.train(cfg, 1, *room, tmp_path / "fresh", progress=False)


def test_a_full_disk_names_the_file_and_keeps_what_was_written(tmp_path, monkeypatch):
    target = tmp_path / "eval" / "metrics.json"
    workdir.write_json(target, {"pq_s": 1.0})

    def full(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(type(target), "write_bytes", full)
    with pytest.raises(workdir.WorkdirWriteError, match=r"metrics\.json: cannot write \(No "
                       r"space left on device\).*files already written are intact"):
        workdir.write_json(target, {"pq_s": 2.0})
    assert workdir.read_json(target) == {"pq_s": 1.0}
    assert [p.name for p in target.parent.iterdir()] == ["metrics.json"]  # no temporary left

    def denied(self, *a, **k):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))

    monkeypatch.setattr(type(target), "mkdir", denied)
    with pytest.raises(workdir.WorkdirWriteError, match=r"new\.png: cannot write \(Permission"):
        workdir.write_png(tmp_path / "sub" / "new.png", np.zeros((2, 2), np.uint8))
    with pytest.raises(workdir.WorkdirWriteError, match=r"m\.jsonl: cannot write"):
        workdir.append_jsonl(tmp_path / "sub" / "m.jsonl", {"step": 1})


def test_the_kill_hook_tears_one_write_and_leaves_the_others_whole(tmp_path):
    code = ("from panrecon_jax import workdir as w; import sys\n"
            "for i in range(3): w.write_bytes(sys.argv[1] + f'/f{i}', b'x' * 100)")
    env = {**os.environ, workdir.KILL_WRITE_ENV: "2", workdir.WRITE_LOG_ENV: str(tmp_path / "log")}
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path)], env=env, cwd=REPO)
    assert proc.returncode == -9
    assert (tmp_path / "f0").read_bytes() == b"x" * 100 and not (tmp_path / "f1").exists()
    torn = [p for p in tmp_path.iterdir() if p.name.startswith(".f1.")]
    assert len(torn) == 1 and torn[0].stat().st_size == 50
    assert (tmp_path / "log").read_text().splitlines() == [str(tmp_path / "f0"),
                                                           str(tmp_path / "f1")]


def _fake_stages(calls):
    """Stage functions writing fixed files, counting their calls."""
    def fn(stage):
        def run(r):
            calls.append(stage)
            out = r.path(stage)
            workdir.write_bytes(out / "a.bin", stage.encode() * 10)
            workdir.write_json(out / "sub" / "b.json", {"stage": stage})
        return run
    return {s: fn(s) for s in pipeline.STAGES}


def test_a_complete_stage_with_a_damaged_output_is_recomputed(tmp_path, monkeypatch):
    calls, lines = [], []
    monkeypatch.setattr(pipeline, "_stage_fns", lambda: _fake_stages(calls))
    monkeypatch.setattr(pipeline, "_print_summary", lambda *a, **k: None)
    config = load_config("configs/smoke.py", {"workdir": str(tmp_path),
                                              "pipeline.stop_after": "stage2"})
    pipeline.run(config, log=lambda m: None)
    marker = json.loads((tmp_path / "association" / "stage.json").read_text())
    assert set(marker["outputs"]) == {"a.bin", "sub/b.json"}
    _truncate(tmp_path / "association" / "sub" / "b.json")
    (tmp_path / "perception" / "stray.txt").write_text("not an output")  # not recorded: ignored
    calls.clear()
    pipeline.run(config, log=lines.append)
    assert calls == ["association", "stage2"]  # it and the stage after it, not the ones before
    assert any("association: 1 output(s) missing or changed since it finished (sub/b.json)"
               in line for line in lines)
    assert workdir.read_json(tmp_path / "association" / "sub" / "b.json") == {"stage":
                                                                              "association"}
    (tmp_path / "stage1" / "stage.json").write_text('{"stage": "sta')  # a torn marker
    _truncate(tmp_path / "config.json")  # a record of the last call only: rewritten
    calls.clear()
    pipeline.run(config, log=lines.append)
    assert calls == ["stage1", "perception", "association", "stage2"]
    assert any("config.json: not valid JSON" in line and "rewritten" in line for line in lines)
    assert workdir.read_json(tmp_path / "config.json")["name"] == "smoke"


def test_the_campaign_comparison_sees_one_changed_byte_and_ignores_timings(tmp_path):
    fc = load_experiment("fault_campaign")
    for name in ("ref", "got"):
        workdir.write_bytes(tmp_path / name / "export" / "mesh.ply", b"ply 123")
        workdir.write_json(tmp_path / name / "stage1" / "stage.json", {"seconds": len(name)})
    workdir.write_bytes(tmp_path / "got" / "stage1" / ".x.tmp", b"torn")  # a kill's temporary
    assert fc.compare_workdirs(tmp_path / "ref", tmp_path / "got") == []
    workdir.write_bytes(tmp_path / "got" / "export" / "mesh.ply", b"ply 124")
    assert fc.compare_workdirs(tmp_path / "ref", tmp_path / "got") == ["differs export/mesh.ply"]
    import random
    done = fc.corrupt_random_file(tmp_path / "got", random.Random(0))
    assert done["file"] == "stage1/stage.json" and done["truncated_to"] < done["size"]


@pytest.mark.slow
def test_the_campaign_runs_one_trial_on_the_smoke_config(tmp_path):
    """Reference run plus one trial (the forced NaN, then resumes): about 3 minutes here."""
    summary = load_experiment("fault_campaign").run_campaign(1, "configs/smoke.py", 0, tmp_path, log=lambda s: None)
    assert summary["trials"] == 1 and not summary["failures"], summary
    assert summary["identical"] + summary["clear_errors"] == 1
    assert summary["nan_stop"]["ok"], summary["nan_stop"]
