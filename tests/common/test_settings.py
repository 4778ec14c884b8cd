from __future__ import annotations

import re
from pathlib import Path

import pytest

from services.common.settings import (
    ServiceSettings,
    SettingsError,
    SimWorkerSettings,
    env_var,
    env_vars,
    load_settings,
)

README = Path(__file__).resolve().parents[2] / "README.md"


@pytest.fixture(autouse=True)
def clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for key in list(os.environ):
        if key.upper().startswith("REFLECTVLM_"):
            monkeypatch.delenv(key)


def test_defaults() -> None:
    s = load_settings(SimWorkerSettings)
    assert (s.host, s.port, s.log_level, s.workers) == ("127.0.0.1", 8001, "info", 1)
    assert (s.model_cache_size, s.default_image_size, s.max_image_size) == (16, 224, 1024)
    assert s.auth_token is None


def test_env_overrides(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("REFLECTVLM_SIM_PORT", "9100")
    monkeypatch.setenv("REFLECTVLM_SIM_LOG_LEVEL", "DEBUG")
    monkeypatch.setenv("reflectvlm_sim_model_cache_size", "8")
    monkeypatch.setenv("REFLECTVLM_SIM_AUTH_TOKEN", "s3cret")
    s = load_settings(SimWorkerSettings)
    assert (s.port, s.log_level, s.model_cache_size) == (9100, "debug", 8)
    assert s.auth_token is not None and s.auth_token.get_secret_value() == "s3cret"
    assert "s3cret" not in repr(s)


def test_overrides_beat_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("REFLECTVLM_SIM_PORT", "9100")
    assert load_settings(SimWorkerSettings, port=9200, host="0.0.0.0").port == 9200


def test_bad_env_value_names_the_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("REFLECTVLM_SIM_PORT", "eighty")
    with pytest.raises(SettingsError) as info:
        load_settings(SimWorkerSettings)
    msg = str(info.value)
    assert "REFLECTVLM_SIM_PORT" in msg and "'eighty'" in msg and "integer" in msg
    assert isinstance(info.value, ValueError)


def test_bad_choice_lists_options(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("REFLECTVLM_SIM_LOG_LEVEL", "loud")
    with pytest.raises(SettingsError, match="REFLECTVLM_SIM_LOG_LEVEL: got 'loud', expected .*'debug'"):
        load_settings(SimWorkerSettings)


def test_out_of_range(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("REFLECTVLM_SIM_DEFAULT_IMAGE_SIZE", "8")
    with pytest.raises(SettingsError, match="REFLECTVLM_SIM_DEFAULT_IMAGE_SIZE: got '8', expected .*16"):
        load_settings(SimWorkerSettings)


def test_bad_override_names_argument() -> None:
    with pytest.raises(SettingsError, match=r"workers \(argument; env REFLECTVLM_SIM_WORKERS\): got 0"):
        load_settings(SimWorkerSettings, workers=0)


def test_cross_field_check() -> None:
    with pytest.raises(SettingsError, match=r"default_image_size \(512\) must be <= max_image_size \(256\)"):
        load_settings(SimWorkerSettings, default_image_size=512, max_image_size=256)


def test_base_needs_port() -> None:
    with pytest.raises(SettingsError, match="REFLECTVLM_PORT: not set"):
        load_settings(ServiceSettings)


def test_env_var_names() -> None:
    assert env_var(SimWorkerSettings, "max_image_size") == "REFLECTVLM_SIM_MAX_IMAGE_SIZE"
    assert set(env_vars(SimWorkerSettings)) == {
        "REFLECTVLM_SIM_HOST",
        "REFLECTVLM_SIM_PORT",
        "REFLECTVLM_SIM_LOG_LEVEL",
        "REFLECTVLM_SIM_WORKERS",
        "REFLECTVLM_SIM_MAX_BODY_BYTES",
        "REFLECTVLM_SIM_AUTH_TOKEN",
        "REFLECTVLM_SIM_MODEL_CACHE_SIZE",
        "REFLECTVLM_SIM_DEFAULT_IMAGE_SIZE",
        "REFLECTVLM_SIM_MAX_IMAGE_SIZE",
        "REFLECTVLM_SIM_STATE_KEY",
    }


def test_every_env_var_is_documented() -> None:
    """Every variable of the six settings classes is in docs/configuration.md (the README
    links there; tests/test_docs.py checks the file is what the settings classes give)."""
    from orchestrator.settings import OrchestratorSettings, WorkerSettings, ZeroShotSettings
    from services.common.settings import DynamicsServerSettings, VLMServerSettings

    configuration = README.parent / "docs" / "configuration.md"
    documented = set(re.findall(r"`(REFLECTVLM_[A-Z0-9_]+)`", configuration.read_text()))
    for cls in (SimWorkerSettings, VLMServerSettings, DynamicsServerSettings, OrchestratorSettings,
                WorkerSettings, ZeroShotSettings):
        missing = set(env_vars(cls)) - documented
        assert not missing, (f"docs/configuration.md lacks {sorted(missing)} of {cls.__name__}: "
                             "run `python scripts/configuration_doc.py`")
