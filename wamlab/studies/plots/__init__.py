"""Figures of the studies: one module per study, called by the notebooks and the studies'
``figures(...)`` functions; the studies themselves compute plain data."""
