"""wamlab.sim — the MuJoCo loco-manipulation world (see DESIGN.md, "Simulation")."""
