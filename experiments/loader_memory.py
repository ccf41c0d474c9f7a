"""Peak memory (RSS) of loading a 7-Scenes folder lazily vs reading every frame eagerly.

Run:  python experiments/loader_memory.py --path ../shared/data/redkitchen-50 [--repeat 40]
Each mode runs in a fresh subprocess so its peak RSS (getrusage ru_maxrss) is its own.
`--repeat k` makes the lazy pass walk the frame list k times over (a k*N-frame scene of the
same files) to show that lazy iteration stays flat in the number of frames.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def run_mode(path: str, mode: str, repeat: int) -> dict:
    import numpy as np

    from panrecon_jax.data.scene import LazyFrames
    from panrecon_jax.data.sevenscenes import load_sevenscenes

    base = peak_mb()
    t0 = time.perf_counter()
    scene = load_sevenscenes(path)
    t_load = time.perf_counter() - t0
    after_load = peak_mb()
    t0 = time.perf_counter()
    if mode == "lazy":
        rgb = LazyFrames(scene.rgb.paths * repeat, scene.rgb.reader, scene.rgb.shape[1:], np.uint8)
        depth = LazyFrames(scene.depth.paths * repeat, scene.depth.reader, scene.depth.shape[1:],
                           np.float32)
        total = 0.0
        for i in range(len(depth)):
            total += float(depth[i].sum()) + float(rgb[i][0, 0, 0])
        frames = len(depth)
    else:
        rgb, depth = scene.rgb[:], scene.depth[:]
        frames = len(depth)
    return {"mode": mode, "frames": frames, "peak_after_imports_mb": round(base, 1),
            "peak_after_load_mb": round(after_load, 1), "peak_mb": round(peak_mb(), 1),
            "load_s": round(t_load, 3), "read_s": round(time.perf_counter() - t0, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--path", default="../shared/data/redkitchen-50")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--mode", choices=("lazy", "eager"), default=None)
    args = parser.parse_args()
    if args.mode:
        print(json.dumps(run_mode(args.path, args.mode, args.repeat)))
        return
    for mode, repeat in (("lazy", 1), ("lazy", args.repeat), ("eager", 1)):
        out = subprocess.run([sys.executable, __file__, "--path", args.path, "--mode", mode,
                              "--repeat", str(repeat)], check=True, capture_output=True, text=True)
        print(out.stdout.strip())


if __name__ == "__main__":
    main()
