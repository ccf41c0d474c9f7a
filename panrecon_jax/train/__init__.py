"""train stage of panrecon_jax (docs/data_flow.md, resume in docs/stages.md)."""
