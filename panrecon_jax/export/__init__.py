"""export stage of panrecon_jax (docs/data_flow.md, files in docs/workdir.md)."""
