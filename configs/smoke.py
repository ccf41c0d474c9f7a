"""A tiny synthetic room for tests: whole pipeline in well under a minute on 2 CPU cores.

Run:  python experiments/reconstruct.py --config configs/smoke.py --workdir /tmp/smoke
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import base  # noqa: E402


def get_config():
    c = base.get_config()
    c.name = "smoke"
    c.data.synthetic.num_frames = 16
    c.data.synthetic.height = 48
    c.data.synthetic.width = 64
    c.data.test_every = 4
    c.data.synthetic.mesh_subdivisions = 0  # 20 cm GT mesh edges: fast tests
    for vol in (c.field.geometry, c.field.color, c.field.semantic, c.field.instance):
        vol.levels = 6
        vol.log2_table = 12
        vol.max_res = 128
    c.field.sdf_hidden = 32
    c.field.color_hidden = 32
    c.field.color_layers = 2
    c.field.semantic_hidden = 32
    c.field.instance_hidden = 32
    c.field.max_instances = 32
    c.field.feature_dim = 8
    c.perception.features.pca_dim = 8
    c.perception.features.pca_samples = 5000
    c.train.stage1_steps = 40
    c.train.stage2_steps = 40
    c.train.batch_rays = 256
    c.train.log_every = 10
    c.train.ckpt_every = 20
    c.geometry.mesh_resolution = 48
    c.geometry.chunk = 8192  # a 48^3 grid needs few points; less padding per query
    c.eval.mesh_samples = 5000
    c.export.path_frames = 2
    return c
