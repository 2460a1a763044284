"""The one accessor of the settings RLlib configs carry, :func:`bidirpen_ray.specs.settings_of`."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from bidirpen_ray.specs import SettingsError, settings_of

KEY = "probe_settings"
HINT = "build the config with probe_config"


@dataclass(frozen=True)
class ProbeSettings:
    width: int


def _read(mapping: dict[str, object]) -> ProbeSettings:
    return settings_of(mapping, KEY, ProbeSettings, owner="the probe module", hint=HINT)


def test_the_settings_are_returned_as_they_are() -> None:
    settings = ProbeSettings(width=3)
    assert _read({KEY: settings, "other": 1}) is settings


def test_a_missing_key_names_owner_key_type_keys_present_and_hint() -> None:
    with pytest.raises(SettingsError) as caught:
        _read({"fcnet_hiddens": [8]})
    message = str(caught.value)
    assert message.startswith(f"the probe module: model_config[{KEY!r}] must be a ProbeSettings")
    assert "got nothing (no such key; keys: ['fcnet_hiddens'])" in message
    assert message.endswith(HINT)
    assert isinstance(caught.value, ValueError)


def test_a_value_of_the_wrong_type_names_what_was_found() -> None:
    with pytest.raises(TypeError) as caught:
        _read({KEY: {"width": 3}})
    message = str(caught.value)
    assert f"[{KEY!r}] must be a ProbeSettings, got dict; {HINT}" in message
    # Both error kinds: the checks it replaced raised one or the other.
    assert isinstance(caught.value, ValueError)
    with pytest.raises(ValueError, match="got NoneType"):
        _read({KEY: None})


def test_the_mapping_is_named_as_the_caller_says() -> None:
    with pytest.raises(SettingsError, match=r"^the learners: learner_config_dict\['spec'\]"):
        settings_of(
            {},
            "spec",
            ProbeSettings,
            owner="the learners",
            hint=HINT,
            mapping_name="learner_config_dict",
        )


def test_object_only_checks_presence() -> None:
    assert settings_of({"alpha": None}, "alpha", object, owner="o", hint="h") is None
    with pytest.raises(SettingsError, match="'alpha'"):
        settings_of({}, "alpha", object, owner="o", hint="h")
