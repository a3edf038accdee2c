""""Did you mean" for unknown names: the nearest of the known ones and how many there are.

One home for the clause that ends a :class:`~wamlab.errors.ConfigError` about an unknown
task, policy, encoder, preset or ``--set`` field, used by the ``wamlab`` command
(:mod:`wamlab.cli.common`) and by :func:`wamlab.train_entry.parse_overrides`. Standard
library only, so that importing it costs nothing.
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["nearest_names", "summarise_choices"]


def nearest_names(word: str, choices: Sequence[str], n: int = 3) -> list[str]:
    """Up to ``n`` of ``choices`` closest to ``word`` (:func:`difflib.get_close_matches`,
    case-insensitive; an empty list when none is reasonably close)."""
    import difflib  # lazy: only a misspelt name needs it; keeps `import wamlab.cli` light

    by_lower: dict[str, str] = {}
    for choice in choices:
        by_lower.setdefault(choice.lower(), choice)
    return [by_lower[c] for c in difflib.get_close_matches(word.lower(), list(by_lower), n=n, cutoff=0.6)]


def summarise_choices(word: str, choices: Sequence[str], what: str, listing: str | None = None) -> str:
    """One short clause for an unknown ``word``: the nearest of ``choices`` and how many there are,
    e.g. ``did you mean 'lr'? (one of 31 train fields; `wamlab list ...` lists them)``."""
    close = nearest_names(word, choices)
    where = f"; {listing} lists them" if listing else ""
    if close:
        return f"did you mean {' or '.join(repr(c) for c in close)}? (one of {len(choices)} {what}{where})"
    if len(choices) <= 4:
        return f"{what}: {', '.join(choices) or 'none'}"
    return f"none of the {len(choices)} {what} is close ({', '.join(choices[:3])}, ...{where})"
