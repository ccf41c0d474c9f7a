"""association stage of panrecon_jax (see DESIGN.md section 2)."""
