"""experiments/benchmark.py: the calibration step is run and its ratios are computed in the
same run, under the system allocator unless asked otherwise (no timing is asserted)."""

import json
import sys

import pytest

from panrecon_jax import allocator
from tests.conftest import load_experiment

bench = load_experiment("benchmark")
# what a tuned process reports: every setting on glibc, nothing elsewhere
TUNING = ({k: v for k, (_, v) in allocator.GLIBC_TUNING.items()}
          if allocator._glibc() is not None else {})


def test_ratios_are_the_calibration_step_over_each_measured_time():
    result = {"calibration": {"step_s": 6.0}, "step_s": 1.5, "reference": {"step_s": 2.0},
              "run": {"total_s": 600.0}}
    assert bench.ratios(result) == {"reference_step": 3.0, "default_step": 4.0,
                                    "run_in_calibration_steps": 100.0}
    result["reference_grad_samples"] = {"8": {"step_s": 1.5}}
    assert bench.ratios(result)["reference_step_grad_samples_8"] == 4.0
    result["run_warm"] = {"total_s": 540.0}
    assert bench.ratios(result)["warm_run_in_calibration_steps"] == 90.0
    assert bench.ratios({"calibration": {"step_s": None}, "step_s": 1.0}) == {
        "reference_step": None, "default_step": None, "run_in_calibration_steps": None}


def test_sections_run_under_the_system_allocator_unless_fast_is_asked(monkeypatch):
    monkeypatch.setenv("LD_PRELOAD", "/some/lib.so")
    monkeypatch.setenv("PANRECON_MALLOC_TUNING", "0")  # a caller's opt-out is not inherited
    env = bench.section_env("system")
    assert "LD_PRELOAD" not in env and env["PANRECON_SYSTEM_MALLOC"] == "1"
    assert "PANRECON_MALLOC_TUNING" not in env  # the system allocator as the project tunes it
    assert bench.section_env("untuned")["PANRECON_MALLOC_TUNING"] == "0"  # glibc's defaults
    monkeypatch.setattr(bench, "fast_malloc_library", lambda: "/opt/libtcmalloc.so")
    assert bench.section_env("fast")["LD_PRELOAD"] == "/opt/libtcmalloc.so"


def test_the_calibration_script_is_run_and_its_json_line_parsed(tmp_path):
    script = tmp_path / "step.py"
    script.write_text("import os, json\nprint('compiling')\n"
                      "print(json.dumps({'step_s': 2.5, 'malloc': os.environ.get("
                      "'PANRECON_SYSTEM_MALLOC')}))\n")
    out = bench.run_calibration(script, bench.section_env("system"))
    assert out == {"step_s": 2.5, "malloc": "1"}
    # tuned: the same script as __main__ of a process that tuned glibc malloc first
    script.write_text("import json, sys\n"
                      "print(json.dumps({'argv': sys.argv, 'name': __name__}))\n")
    out = bench.run_calibration(script, bench.section_env("system"), tuned=True)
    assert out == {"argv": [str(script)], "name": "__main__", "malloc_tuning": TUNING}
    out = bench.run_calibration(script, bench.section_env("untuned"), tuned=True)
    assert out["malloc_tuning"] == {}
    script.write_text("import sys; sys.exit('no jax here')\n")
    with pytest.raises(RuntimeError, match="no jax here"):
        bench.run_calibration(script, {})


def test_a_section_runs_in_its_own_process_and_reports_its_tuning(monkeypatch):
    monkeypatch.setitem(bench.SECTIONS, "machine", ("machine_info", "machine", {}))
    out = bench.run_section("machine", bench.section_env("system"))
    assert out["cores"] >= 1 and out["malloc_tuning"] == TUNING
    assert bench.run_section("machine", bench.section_env("untuned"))["malloc_tuning"] == {}


def test_main_without_the_calibration_script_says_why_and_gives_no_ratios(tmp_path, monkeypatch,
                                                                          capsys):
    monkeypatch.setattr(bench, "run_section", lambda name, env: {
        "step_s": 1.0, "reference": {"step_s": 2.0}, "malloc_tuning": {"M_ARENA_MAX": 1}})
    monkeypatch.setattr(sys, "argv", ["benchmark.py", "--json", "--only=field",
                                      f"--calibration={tmp_path / 'missing.py'}"])
    bench.main()
    out = json.loads(capsys.readouterr().out)
    assert out["calibration"]["step_s"] is None and "not found" in out["calibration"]["note"]
    assert out["ratios"]["reference_step"] is None
    assert out["malloc_tuning"] == {"M_ARENA_MAX": 1} and "malloc_tuning" not in out.get(
        "reference", {})
    assert out["machine"]["cores"] >= 1 and "cpu" in out["machine"]


def test_pairs_time_the_reference_beside_the_calibration_in_alternating_order(tmp_path,
                                                                           monkeypatch, capsys):
    timeline = []  # what ran, in order; the machine slows down 10 % at every step
    slow = iter(1.1 ** k for k in range(100))

    def calibration(script, env, tuned=False):
        timeline.append("calibration")
        return {"step_s": 3.0 * next(slow)}

    def section(name, env):
        timeline.append(name)
        return {"step_s": 1.0 * next(slow), "reference": {"step_s": 2.0}, "malloc_tuning": {}}

    script = tmp_path / "step.py"
    script.write_text("")
    monkeypatch.setattr(bench, "run_calibration", calibration)
    monkeypatch.setattr(bench, "run_section", section)
    monkeypatch.setattr(sys, "argv", ["benchmark.py", "--json", "--only=field", "--pairs=3",
                                      "--allocator=untuned", f"--calibration={script}"])
    bench.main()
    out = json.loads(capsys.readouterr().out)
    pairs = timeline[3:]  # calibration, the field section, calibration, then the pairs
    assert pairs == ["calibration", "reference", "reference", "calibration",
                     "calibration", "reference"]
    runs = out["paired_reference"]["runs"]
    assert [r["order"][0] for r in runs] == ["calibration", "reference", "calibration"]
    # each ratio compares neighbours: 3x, except the drift of the one step between them
    assert [round(r["ratio"], 6) for r in runs] == [round(3 / 1.1, 6), round(3 * 1.1, 6),
                                                    round(3 / 1.1, 6)]
    assert out["ratios"]["reference_step_paired"] == pytest.approx(3 / 1.1)
    assert out["paired_reference"]["ratio_max"] == pytest.approx(3.3)
    monkeypatch.setattr(sys, "argv", ["benchmark.py", "--only=reference"])
    with pytest.raises(SystemExit):  # the reference alone is --pairs' part, not a section
        bench.main()
    assert "timed by --pairs" in capsys.readouterr().err
    monkeypatch.setattr(sys, "argv", ["benchmark.py", "--json", "--only=field", "--pairs=2",
                                      f"--calibration={tmp_path / 'missing.py'}"])
    bench.main()
    out = json.loads(capsys.readouterr().out)
    assert "not found" in out["paired_reference"]["note"]
    assert "reference_step_paired" not in out["ratios"]


def test_the_paired_ratio_is_not_carried_over_to_the_tuned_calibration():
    result = {"calibration": {"step_s": 3.0}, "calibration_tuned": {"step_s": 2.0},
              "reference": {"step_s": 1.0}, "paired_reference": {"ratio_median": 3.1}}
    assert bench.ratios(result)["reference_step_paired"] == 3.1
    assert "reference_step_paired" not in bench.ratios(result, "calibration_tuned")


def test_the_timed_run_compiles_into_the_cache_it_is_given_not_the_users(tmp_path, monkeypatch):
    seen = {}

    def fake_run(cmd, env, **kw):
        seen["cmd"], seen["env"] = cmd, env
        workdir = tmp_path / "wd"
        (workdir / "eval").mkdir(parents=True)
        (workdir / "eval" / "timings.json").write_text(json.dumps({"stage1": 2.0, "total": 2.0}))
        return type("Done", (), {"returncode": 0, "stderr": ""})()

    monkeypatch.setattr(bench.subprocess, "run", fake_run)
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "/home/me/warm")
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    monkeypatch.setenv("PANRECON_SOMETHING", "1")
    env = bench.section_env("system")
    assert not any(k.startswith(("JAX_COMPILATION", "JAX_PERSISTENT")) for k in env)
    assert env["PANRECON_SOMETHING"] == "1"
    out = bench.run_default(env, tmp_path / "wd", ["--config.seed=1"], tmp_path / "xla")
    assert f"--config.pipeline.compile_cache_dir={tmp_path / 'xla'}" in seen["cmd"]
    assert seen["cmd"][-1] == "--config.seed=1"  # the caller's overrides come last and win
    assert seen["env"] == env
    assert out["total_s"] == 2.0 and out["stages"] == {"stage1": 2.0}
