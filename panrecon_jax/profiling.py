"""jax.profiler traces of a run (config.pipeline.profile_dir; docs/stages.md, "Profiling").

With `pipeline.profile_dir` set, every stage the pipeline runs writes a trace under
`<profile_dir>/<stage>/` (TensorBoard's profile plugin or XProf read the `.xplane.pb`; the
`perfetto_trace.json.gz` beside it opens in ui.perfetto.dev; `experiments/profile_step.py`
traces one step alone and sums its ops by source). A training stage traces a window of
`pipeline.profile_steps` steps after its first, compiling, step, each step annotated
(`jax.profiler.StepTraceAnnotation`), so the trace holds steady-state steps and stays small;
the other stages are traced whole. Only one trace can run at a time in a process, hence the
split: the pipeline wraps the stages that do not train, the loop opens its own window.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

TRAINING_STAGES = ("stage1", "stage2")


def profile_root(config) -> Path | None:
    """The trace folder of the run, or None when profiling is off."""
    root = str(config.pipeline.profile_dir)
    return Path(root) if root else None


def stage_trace(config, stage: str):
    """A context that traces a whole non-training stage into <profile_dir>/<stage>/."""
    root = profile_root(config)
    if root is None or stage in TRAINING_STAGES:
        return contextlib.nullcontext()
    import jax  # the pipeline's CLI imports this module before it needs JAX

    return jax.profiler.trace(str(root / stage), create_perfetto_trace=True)


class StepWindow:
    """Traces training steps first .. first + steps - 1 into <profile_dir>/stage<k>/ (nothing
    when profiling is off or not `enabled`).

    Call `step(n)` around each step's dispatch (a context: the step's annotation) and
    `done(n, out)` after it; `close()` ends a window a short run did not finish.
    """

    def __init__(self, config, stage: int, first: int, *, enabled: bool = True):
        root = profile_root(config) if enabled else None
        self.steps = int(config.pipeline.profile_steps) if root is not None else 0
        self.dir = None if root is None else root / f"stage{stage}"
        self.first, self.last = first, first + self.steps - 1
        self.name, self.active = f"stage{stage}_step", False

    def step(self, n: int):
        if self.steps <= 0 or not self.first <= n <= self.last:
            return contextlib.nullcontext()
        import jax

        if not self.active:
            jax.profiler.start_trace(str(self.dir), create_perfetto_trace=True)
            self.active = True
        return jax.profiler.StepTraceAnnotation(self.name, step_num=n)

    def done(self, n: int, out) -> None:
        if self.active and n >= self.last:
            import jax

            jax.block_until_ready(out)  # the window holds the whole of its last step
            self.close()

    def close(self) -> None:
        if self.active:
            import jax

            self.active = False
            jax.profiler.stop_trace()
