"""wamlab.viz — plotting/saving helpers, meshcat live view, Rerun logging."""
