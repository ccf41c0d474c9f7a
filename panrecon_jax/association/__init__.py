"""association stage of panrecon_jax (docs/data_flow.md, docs/method.md): NumPy and SciPy
only, no jax.

associate(mesh, K, c2w, depth, labels, classes, config.association) -> AssociationResult;
save_association / load_association for the workdir.
"""

from panrecon_jax.association.associate import METHODS, AssociationResult, associate
from panrecon_jax.association.store import is_complete, load_association, save_association

__all__ = ["METHODS", "AssociationResult", "associate", "is_complete", "load_association",
           "save_association"]
