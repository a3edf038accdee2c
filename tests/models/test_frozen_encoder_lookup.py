"""Model constructors (and their lazy frozen-encoder lookups) never train an encoder: with an
empty encoder cache they raise ``EncoderNotTrainedError`` naming the command that builds it."""

from __future__ import annotations

import pytest

from wamlab.encoders.registry import ENV_PRESET, ENV_WEIGHTS, EncoderNotTrainedError, build_command
from wamlab.errors import WamlabError
from wamlab.policy import make_policy


@pytest.fixture
def empty_cache(tmp_path, monkeypatch):
    """A fresh, empty ``WAMLAB_CACHE``; no user weights, no preset override."""
    root = tmp_path / "wamlab-cache"
    monkeypatch.setenv("WAMLAB_CACHE", str(root))
    for var in (ENV_PRESET, *ENV_WEIGHTS.values(), "WAMLAB_FRESH", "WAMLAB_FRESH_SINCE"):
        monkeypatch.delenv(var, raising=False)
    return root


def _lookups():
    def rise():
        make_policy("rise", preset="test", vision="semantic", device="cpu")

    def being():
        make_policy("being", preset="test", device="cpu").visual_encoder()

    def flomo():
        make_policy("flomo", preset="test", device="cpu").encoder()

    return {"rise": (rise, "semantic"), "being": (being, "semantic"), "flomo": (flomo, "reconstruction")}


@pytest.mark.parametrize("policy", ["rise", "being", "flomo"])
def test_a_missing_frozen_encoder_raises_naming_its_build_command(empty_cache, policy):
    lookup, encoder = _lookups()[policy]
    with pytest.raises(EncoderNotTrainedError) as err:
        lookup()
    message = str(err.value)
    assert isinstance(err.value, WamlabError)
    assert "\n" not in message
    preset = message.split("(preset '", 1)[1].split("'", 1)[0]  # the model config's encoder preset
    assert f"`{build_command(encoder, preset)}`" in message
    assert not (empty_cache / "encoders").exists()  # nothing was trained or written
