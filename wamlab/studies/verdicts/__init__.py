"""The verdicts of the study notebooks: per study, ``claims(...) -> list[Claim]`` computed from
the numbers a run saved, with the paper's constants beside them.

One module per study (``wamlab.studies.verdicts.<study>``). They live apart from the study
modules on purpose: a study module is a root of its cached builds' code keys
(:mod:`wamlab.codekey`), so a verdict kept there would retrain the study's models whenever
a verdict changed. No study module imports this package.
"""
