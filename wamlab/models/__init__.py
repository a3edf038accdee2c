"""wamlab.models — one folder per system (being/ flomo/ mimo/ last/ rise/ baselines/).

Each holds ``config.py`` (a :class:`wamlab.policy.PolicyConfig` subclass with "cpu" and
"paper" presets) and its model module, a :class:`wamlab.policy.Policy` registered with
:func:`wamlab.policy.register_policy`; build one by name with
:func:`wamlab.policy.make_policy`.

Shared by the models: :mod:`wamlab.models.common` (batch helpers, the masked regression
loss, the CVAE KL) and :mod:`wamlab.models.dit` (the GR00T-style observation tokenizer and
DiT action head).
"""
