"""Fault campaign: SIGKILL the pipeline at random moments, resume it, compare with an unbroken run.

  python experiments/fault_campaign.py --trials 20 --config configs/smoke.py --json --seed 0

Runs `experiments/reconstruct.py` once uninterrupted into a reference workdir (logging every
atomic write, `workdir.WRITE_LOG_ENV`), then per trial, in a fresh workdir:
  1. a first call killed with SIGKILL inside a random atomic write of the reference's write
     sequence (checkpoint, PNG or other file: `workdir.KILL_WRITE_ENV` tears the temporary
     file, then kills), or at a random time inside a random stage (drawn from the reference's
     per-stage seconds, counted from the line that starts the stage), or (trial 0) by the
     forced NaN of `train.debug_nan_at_step`, whose message must name the step and the last
     finite checkpoint;
  2. sometimes a second timed kill of the resumed call;
  3. sometimes a corrupted file between kill and resume: a checkpoint, a perception label
     PNG or a JSON truncated to a random length;
  4. the same command until it finishes, then every output compared with the reference
     byte for byte (metrics, meshes, label PNGs, renders, features, checkpoints: params and
     optimiser state), except the files that hold timings or the workdir path (VOLATILE).
A trial counts as identical (all outputs equal), a clear error (a resume after corruption
stops with a message naming the corrupted file) or a failure (anything else, listed).
Prints {"trials", "identical", "recovered_corruptions", "clear_errors", "failures", ...}.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from panrecon_jax import workdir as wd  # noqa: E402

STAGES = ("stage1", "perception", "association", "stage2", "export", "eval")  # pipeline.STAGES
# files whose bytes carry timings or the workdir path: not compared (a JSON elsewhere is
# compared without its timing keys, TIMING_KEYS)
VOLATILE = ("config.json", "eval/timings.json", "eval/report.md")
VOLATILE_NAMES = ("stage.json", "metrics.jsonl")
TIMING_KEYS = ("timings", "seconds")  # and keys starting with "time_"
# what a trial may truncate, by workdir-relative path
CORRUPTIBLE = {"checkpoint": lambda rel: rel.endswith(".state.msgpack"),
               "perception_png": lambda rel: rel.startswith("perception/")
               and rel.endswith((".semantic.png", ".instance.png")),
               "json": lambda rel: rel.endswith(".json")}


def reconstruct_cmd(code: Path, config: str, workdir: Path) -> list[str]:
    """The main job of the repository at `code` (run with cwd = code)."""
    return [sys.executable, str(code / "experiments" / "reconstruct.py"), "--config", config,
            "--workdir", str(workdir)]


class Call:
    """One reconstruct.py process; kill_after(stage, seconds) SIGKILLs it inside that stage."""

    def __init__(self, cmd: list[str], env: dict | None = None, *,
                 kill_stage: str | None = None, kill_delay_s: float = 0.0, cwd: Path = REPO):
        self.t0 = time.monotonic()
        self.killed_by_timer = False
        self.stage_starts: dict[str, float] = {}
        self.out: list[str] = []
        self.err: list[str] = []
        self._kill = (kill_stage, kill_delay_s)
        self.proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, start_new_session=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        self._readers = [threading.Thread(target=self._read, args=(self.proc.stdout, self.out,
                                                                   True), daemon=True),
                         threading.Thread(target=self._read, args=(self.proc.stderr, self.err,
                                                                   False), daemon=True)]
        for t in self._readers:
            t.start()
        if kill_stage == "startup":
            self._arm()

    def _arm(self) -> None:
        timer = threading.Timer(self._kill[1], self._sigkill)
        timer.daemon = True
        timer.start()

    def _sigkill(self) -> None:
        if self.proc.poll() is None:
            self.killed_by_timer = True
            os.killpg(self.proc.pid, signal.SIGKILL)

    def _read(self, stream, lines: list[str], watch: bool) -> None:
        for line in stream:
            lines.append(line.rstrip("\n"))
            m = re.match(r"^\[\d+/\d+\] (\w+) \.\.\.$", line.strip()) if watch else None
            if m:
                self.stage_starts[m.group(1)] = time.monotonic() - self.t0
                if m.group(1) == self._kill[0]:
                    self._arm()

    def wait(self, timeout_s: float) -> int:
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            rc = self.proc.wait()
            self.err.append(f"fault_campaign: timed out after {timeout_s:.0f} s")
        for t in self._readers:
            t.join(timeout=10)
        self.seconds, self.rc = time.monotonic() - self.t0, rc
        return rc


def output_files(workdir: Path, *, volatile: bool = True) -> dict[str, Path]:
    """A workdir's files by relative path, hidden ones (temporaries, the lock) excluded, and
    with volatile=True also the VOLATILE ones (those not compared)."""
    out = {}
    for p in sorted(workdir.rglob("*")):
        rel = p.relative_to(workdir).as_posix()
        if p.is_file() and not any(part.startswith(".") for part in rel.split("/")) and not (
                volatile and (rel in VOLATILE or p.name in VOLATILE_NAMES)):
            out[rel] = p
    return out


def _newest_checkpoints_only(files: dict[str, Path]) -> dict[str, Path]:
    """Drop all checkpoint files but each stage's newest, and ckpt/meta.json: a slow call may
    add a wall-time checkpoint (train.ckpt_every_s), which changes which older ones are kept."""
    newest = {}
    for rel in files:
        if rel.endswith(".state.msgpack"):
            folder = rel.rsplit("/", 1)[0]
            newest[folder] = max(newest.get(folder, rel), rel)
    return {rel: p for rel, p in files.items() if not (
        "/ckpt/" in f"/{rel}" and rel not in newest.values())}


def compare_workdirs(reference: Path, trial: Path) -> list[str]:
    """The differences of trial's outputs from reference's ([] = identical bytes everywhere)."""
    ref = _newest_checkpoints_only(output_files(reference))
    got = _newest_checkpoints_only(output_files(trial))
    diffs = [f"missing {k}" for k in ref if k not in got]
    diffs += [f"extra {k}" for k in got if k not in ref]
    diffs += [f"differs {k}" for k in ref if k in got and not _same(ref[k], got[k])]
    return diffs


def _same(a: Path, b: Path) -> bool:
    """Equal bytes, or for JSON equal content once timing keys are dropped."""
    if a.read_bytes() == b.read_bytes():
        return True
    if a.suffix != ".json":
        return False
    try:
        return _untimed(json.loads(a.read_text())) == _untimed(json.loads(b.read_text()))
    except ValueError:
        return False


def _untimed(obj):
    if isinstance(obj, dict):
        return {k: _untimed(v) for k, v in obj.items()
                if k not in TIMING_KEYS and not k.startswith("time_")}
    return [_untimed(v) for v in obj] if isinstance(obj, list) else obj


def corrupt_random_file(workdir: Path, rng: random.Random) -> dict | None:
    """Truncate a random checkpoint, perception label PNG or JSON of workdir; what was done."""
    files = output_files(workdir, volatile=False)
    kinds = {k: [files[rel] for rel in sorted(files) if wanted(rel)]
             for k, wanted in CORRUPTIBLE.items()}
    kinds = {k: v for k, v in kinds.items() if v}
    if not kinds:
        return None
    kind = rng.choice(sorted(kinds))
    path = rng.choice(kinds[kind])
    size = path.stat().st_size
    keep = int(size * rng.uniform(0.0, 0.9))
    with open(path, "r+b") as f:
        f.truncate(keep)
    return {"kind": kind, "file": path.relative_to(workdir).as_posix(), "size": size,
            "truncated_to": keep}


def run_reference(code: Path, config: str, root: Path, timeout_s: float) -> dict:
    """The uninterrupted run: its workdir, write sequence and per-stage start times / seconds."""
    ref = root / "reference"
    shutil.rmtree(ref, ignore_errors=True)
    log = root / "reference_writes.log"
    log.unlink(missing_ok=True)
    call = Call(reconstruct_cmd(code, config, ref), {wd.WRITE_LOG_ENV: str(log)}, cwd=code)
    rc = call.wait(timeout_s)
    if rc != 0:
        raise RuntimeError(f"the reference run failed (rc {rc}):\n" + "\n".join(call.err[-30:]))
    seconds = {s: float(wd.read_json(ref / s / "stage.json")["seconds"]) for s in STAGES}
    writes = [str(Path(p).relative_to(ref)) if Path(p).is_relative_to(ref) else p
              for p in log.read_text().splitlines()]  # the n-th is KILL_WRITE_ENV=n's file
    return {"dir": ref, "writes": writes, "seconds": seconds, "total_s": call.seconds,
            "startup_s": min(call.stage_starts.values(), default=5.0)}


def _write_kind(rel: str) -> str:
    return ("checkpoint" if "/ckpt/" in f"/{rel}" else "png" if rel.endswith(".png")
            else "other")


def plan_trial(index: int, ref: dict, rng: random.Random, steps: int) -> dict:
    """The faults of one trial: its first kill, maybe a second, maybe a corruption."""
    if index == 0:
        first = {"how": "nan", "step": rng.randint(1, steps)}
    elif rng.random() < 0.5:
        by_kind: dict[str, list[int]] = {}
        for i, rel in enumerate(ref["writes"], start=1):
            by_kind.setdefault(_write_kind(rel), []).append(i)
        kind = rng.choice(sorted(by_kind))
        n = rng.choice(by_kind[kind])
        first = {"how": "write", "n": n, "kind": kind, "file": ref["writes"][n - 1]}
    else:
        first = _timed_kill(ref, rng)
    second = _timed_kill(ref, rng) if rng.random() < 0.4 else None
    return {"first": first, "second": second, "corrupt": rng.random() < 0.5}


def _timed_kill(ref: dict, rng: random.Random) -> dict:
    stage = rng.choice(("startup", *STAGES))
    span = ref["startup_s"] if stage == "startup" else ref["seconds"][stage]
    return {"how": "time", "stage": stage, "after_s": round(rng.uniform(0.0, 1.05 * span), 2)}


def run_trial(index: int, ref: dict, code: Path, config: str, root: Path, rng: random.Random,
              *, steps: int, timeout_s: float) -> dict:
    """Kill, maybe corrupt, resume until done; the outcome and what happened."""
    work = root / f"trial_{index:03d}"
    shutil.rmtree(work, ignore_errors=True)
    plan = plan_trial(index, ref, rng, steps)
    rec: dict = {"trial": index, "plan": plan, "calls": []}
    cmd = reconstruct_cmd(code, config, work)

    def call(fault: dict | None) -> Call:
        env, c, kill_stage, delay = {}, cmd, None, 0.0
        if fault and fault["how"] == "write":
            env[wd.KILL_WRITE_ENV] = str(fault["n"])
        elif fault and fault["how"] == "nan":
            c = cmd + [f"--config.train.debug_nan_at_step={fault['step']}"]
        elif fault:
            kill_stage, delay = fault["stage"], fault["after_s"]
        proc = Call(c, env, kill_stage=kill_stage, kill_delay_s=delay, cwd=code)
        proc.wait(timeout_s)
        rec["calls"].append({"fault": fault and fault["how"], "rc": proc.rc,
                             "seconds": round(proc.seconds, 1),
                             "stages_started": sorted(proc.stage_starts, key=STAGES.index)})
        return proc

    first = call(plan["first"])
    if plan["first"]["how"] == "nan":
        rec["nan"] = _nan_outcome(first, plan["first"]["step"])
    if plan["second"] and first.rc != 0:
        call(plan["second"])
    if plan["corrupt"]:
        rec["corrupted"] = corrupt_random_file(work, rng)
    for _ in range(3):  # the same command until it finishes (a fault-free call should)
        last = call(None)
        if last.rc == 0:
            break
        if rec.get("corrupted") and _names(last, rec["corrupted"]["file"]):
            rec["outcome"] = "clear_error"
            rec["error"] = _error_tail(last)
            return rec
    if last.rc != 0:
        rec["outcome"], rec["error"] = "failure", _error_tail(last)
        return rec
    text = "\n".join(last.out + last.err)
    rec["detected"] = bool(rec.get("corrupted")) and any(
        w in text for w in ("damaged", "unreadable", "changed since it finished"))
    diffs = compare_workdirs(ref["dir"], work)
    leftovers = [p.name for p in work.rglob(".*") if p.is_file() and p.name != ".lock"]
    rec["leftover_temporaries"] = len(leftovers)
    if diffs:
        rec["outcome"], rec["diffs"] = "failure", diffs[:20]
    elif rec.get("nan") and not rec["nan"]["ok"]:
        rec["outcome"] = "failure"
    else:
        rec["outcome"] = "identical"
        shutil.rmtree(work, ignore_errors=True)
    return rec


def _names(proc: Call, rel: str) -> bool:
    """Whether the call's error output names the file (by its workdir-relative path)."""
    return rel in "\n".join(proc.err[-40:] + proc.out[-10:])


def _error_tail(proc: Call) -> list[str]:
    return [line for line in proc.err if line.strip()][-4:]


def _nan_outcome(proc: Call, step: int) -> dict:
    """The forced NaN must stop the run, naming the step and the last finite checkpoint."""
    text = "\n".join(proc.err)
    m = re.search(r"non-finite loss at step (\d+).*?(the last finite checkpoint, step \d+, is "
                  r"kept in \S+|no checkpoint was written yet)", text)
    ok = proc.rc != 0 and m is not None and int(m.group(1)) == step
    return {"ok": ok, "step": step, "message": m.group(0) if m else _error_tail(proc)}


def run_campaign(trials: int, config: str, seed: int, root: Path, *, code: Path = REPO,
                 log=lambda s: print(s, file=sys.stderr, flush=True)) -> dict:
    """The reference run, then `trials` fault trials of the repository at `code`; the summary."""
    from panrecon_jax.config import load_config

    cfg = load_config(str(code / config))
    steps = min(int(cfg.train.stage1_steps) if int(cfg.train.steps) < 0 else int(cfg.train.steps),
                10_000)
    rng = random.Random(seed)
    t0 = time.monotonic()
    log(f"fault_campaign: reference run of {config} in {root / 'reference'} ...")
    ref = run_reference(code, config, root, timeout_s=3600)
    log(f"  {ref['total_s']:.0f} s, {len(ref['writes'])} atomic writes, stages "
        + ", ".join(f"{s} {v:.1f} s" for s, v in ref["seconds"].items()))
    timeout_s = max(10 * ref["total_s"], 300)
    results = []
    for i in range(trials):
        rec = run_trial(i, ref, code, config, root, rng, steps=steps, timeout_s=timeout_s)
        results.append(rec)
        log(f"  trial {i}: {rec['outcome']}  plan {json.dumps(rec['plan'])}"
            + (f"  corrupted {rec['corrupted']['file']}" if rec.get("corrupted") else "")
            + (f"  calls rc {[c['rc'] for c in rec['calls']]}")
            + (f"  {rec.get('diffs') or rec.get('error') or ''}"))
    corrupted = [r for r in results if r.get("corrupted")]
    return {
        "trials": trials,
        "identical": sum(r["outcome"] == "identical" for r in results),
        "recovered_corruptions": sum(r["outcome"] == "identical" for r in corrupted),
        "clear_errors": sum(r["outcome"] == "clear_error" for r in results),
        "failures": [{k: r.get(k) for k in ("trial", "plan", "corrupted", "calls", "error",
                                            "diffs")} for r in results
                     if r["outcome"] == "failure"],
        "corruptions": [{"trial": r["trial"], **r["corrupted"], "outcome": r["outcome"],
                         "detected": r.get("detected")} for r in corrupted],
        "nan_stop": next((r["nan"] for r in results if "nan" in r), None),
        "kills": sum(c["rc"] == -signal.SIGKILL for r in results for c in r["calls"]),
        "config": config, "seed": seed, "code": str(code),
        "seconds": round(time.monotonic() - t0, 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--config", default="configs/smoke.py")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    ap.add_argument("--root", default="", help="folder for the workdirs (default: a new temp dir)")
    ap.add_argument("--keep", action="store_true", help="keep the reference workdir")
    ap.add_argument("--code", default=str(REPO),
                    help="repository whose experiments/reconstruct.py runs (default: this one; "
                         "a frozen copy, e.g. `git archive HEAD`, keeps edits made during a long "
                         "campaign out of it)")
    args = ap.parse_args(argv)
    root = Path(args.root) if args.root else Path(tempfile.mkdtemp(prefix="fault_campaign_"))
    root.mkdir(parents=True, exist_ok=True)
    summary = run_campaign(args.trials, args.config, args.seed, root,
                           code=Path(args.code).resolve())
    if not args.keep:
        shutil.rmtree(root / "reference", ignore_errors=True)
    if args.json:
        print(json.dumps(summary))
    else:
        print(json.dumps(summary, indent=2))
    return 0 if not summary["failures"] else 1


if __name__ == "__main__":
    sys.exit(main())
