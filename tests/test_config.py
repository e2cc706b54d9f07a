"""Settings: profiles load, bad values are refused with the key, value and rule."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.config import SettingsError, available_profiles, load_settings


def test_defaults_load() -> None:
    s = load_settings()
    assert s.guidance.switch_distance_m == 6.0
    assert s.guidance.cut_height_m == 0.2
    assert s.estimator.rate_hz == 100.0


@pytest.mark.parametrize("profile", ["m100", "sim", "px4-sitl"])
def test_every_bundled_profile_loads(profile: str) -> None:
    assert profile in available_profiles()
    s = load_settings(profile)
    assert s.profile == profile


def test_profile_by_path(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text("[airframe]\nmass_kg = 3.1\n")
    assert load_settings(f).airframe.mass_kg == 3.1


def test_bad_value_names_key_value_and_rule(tmp_path: Path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text("[guidance]\nswitch_distance_m = -1.0\n")
    with pytest.raises(SettingsError) as exc:
        load_settings(f)
    msg = str(exc.value)
    assert "guidance.switch_distance_m" in msg
    assert "-1.0" in msg
    assert "greater than 0.5" in msg


def test_unknown_key_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "typo.toml"
    f.write_text("[guidance]\nswitch_distanse_m = 6.0\n")
    with pytest.raises(SettingsError, match=r"guidance.switch_distanse_m .*unknown key"):
        load_settings(f)


def test_unknown_profile_lists_available() -> None:
    with pytest.raises(SettingsError, match="available: .*m100"):
        load_settings("no-such-profile")


def test_invalid_toml_is_reported(tmp_path: Path) -> None:
    f = tmp_path / "broken.toml"
    f.write_text("[guidance\n")
    with pytest.raises(SettingsError, match="not valid TOML"):
        load_settings(f)


def test_environment_overrides_profile(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ROOFLANDER_GUIDANCE__SWITCH_DISTANCE_M", "5.5")
    assert load_settings("sim").guidance.switch_distance_m == 5.5


def test_bad_environment_override_is_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ROOFLANDER_AIRFRAME__MASS_KG", "-2")
    with pytest.raises(
        SettingsError,
        match=r"(?s)environment overrides ROOFLANDER_AIRFRAME__MASS_KG.*airframe.mass_kg = .-2.",
    ):
        load_settings()


def test_unauthenticated_sim_feeds_stay_on_loopback(tmp_path: Path) -> None:
    f = tmp_path / "feeds.toml"
    f.write_text('[vehicle.feeds]\nhost = "0.0.0.0"\n')
    with pytest.raises(SettingsError, match=r"vehicle.feeds.host = '0.0.0.0'.*loopback"):
        load_settings(f)
    f.write_text('[vehicle.feeds]\nhost = "127.0.0.2"\n')
    assert load_settings(f).vehicle.feeds.host == "127.0.0.2"
