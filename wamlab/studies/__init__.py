"""wamlab.studies — the analyses the notebooks call (one function per study, each tested)."""
