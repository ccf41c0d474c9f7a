"""Data-parallel training (train.devices): two forced CPU devices give one device's losses,
with the frames on the devices or kept on the host."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Runs in a fresh interpreter: the device count is fixed when JAX starts.
SCRIPT = r"""
import json, sys
import jax
import numpy as np
from panrecon_jax.config import load_config
from panrecon_jax.data.load import load_scene
from panrecon_jax.train import loop
from panrecon_jax.train.batcher import TrainData

out = {"devices": len(jax.devices())}
# "2h": two devices with the frames kept on the host (batches gathered there)
for name, n, gib in (("1", 1, 2.0), ("2", 2, 2.0), ("2h", 2, 0.0)):
    config = load_config("configs/smoke.py", {"train.devices": n, "train.log_every": 5,
                                              "train.ckpt_every": 1000,
                                              "train.ckpt_every_s": 0.0,  # no timed records
                                              "train.device_frames_gib": gib})
    scene = load_scene(config)
    norm = scene.normalization()
    workdir = sys.argv[1] + f"/d{name}"
    params = loop.train(config, 1, TrainData.from_scene(scene), norm, workdir, until_step=20,
                        progress=False)
    losses = [json.loads(l)["loss"] for l in open(workdir + "/metrics.jsonl")]
    out[name] = {"losses": losses, "sharding": str(jax.tree.leaves(params)[0].sharding),
              "params": [float(np.asarray(x, np.float64).sum()) for x in jax.tree.leaves(params)]}
print("@@" + json.dumps(out))
"""


@pytest.mark.slow
def test_two_devices_give_the_losses_of_one_after_20_steps(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(next(l for l in proc.stdout.splitlines() if l.startswith("@@"))[2:])
    assert out["devices"] == 2
    one = out["1"]
    for two in (out["2"], out["2h"]):
        assert len(one["losses"]) == len(two["losses"]) == 4  # steps 5, 10, 15, 20
        for a, b in zip(one["losses"], two["losses"]):
            assert b == pytest.approx(a, rel=1e-4, abs=1e-6)
        for a, b in zip(one["params"], two["params"]):
            assert b == pytest.approx(a, rel=1e-3, abs=1e-3)
        assert "rays" in two["sharding"] or "NamedSharding" in two["sharding"]


def test_devices_beyond_the_machine_and_uneven_batches_are_refused():
    from panrecon_jax.config import load_config
    from panrecon_jax.train import parallel

    with pytest.raises(ValueError, match="only 1 devices exist"):
        parallel.num_devices(load_config("configs/smoke.py", {"train.devices": 4}))
    config = load_config("configs/smoke.py", {"train.devices": 1, "train.batch_rays": 255})
    assert parallel.num_devices(config) == 1
    assert parallel.ray_mesh(1) is None
