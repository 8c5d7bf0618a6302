"""Settings from MESHTEX_* variables: list settings as comma lists or JSON arrays, entries checked when
the settings are made, and the API's refusal to serve openly with a real Redis."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from service.domain.settings import Settings, hash_key


def test_list_settings_read_comma_lists_and_json_arrays(monkeypatch):
    monkeypatch.setenv("MESHTEX_CORS_ORIGINS", "https://a.example, https://b.example,")
    monkeypatch.setenv("MESHTEX_WEBHOOK_ALLOW_HOSTS", '[" Hooks.Internal", "10.0.0.5 "]')
    monkeypatch.setenv("MESHTEX_API_KEYS", f"alice={hash_key('a')},bob={hash_key('b')}")
    s = Settings()
    assert s.cors_origins == ["https://a.example", "https://b.example"]
    assert s.webhook_hosts == {"hooks.internal", "10.0.0.5"}
    assert s.key_table == {hash_key("a"): ("alice", False), hash_key("b"): ("bob", False)}


@pytest.mark.parametrize(
    ("name", "value", "says"),
    [
        ("MESHTEX_API_KEYS", "alice=not-a-hash", "name=<sha256 hex>"),
        ("MESHTEX_ADMIN_KEYS", "=" + "0" * 64, "name=<sha256 hex>"),
        ("MESHTEX_WEBHOOK_SECRETS", "alice", "name=whsec_"),
        ("MESHTEX_WEBHOOK_SECRET", "not-a-secret", "MESHTEX_WEBHOOK_SECRET"),
        ("MESHTEX_MEMORY_BUDGET", "twelve", "MESHTEX_MEMORY_BUDGET"),
        ("MESHTEX_MEMORY_BUDGET", "1MiB", "at least 64 MiB"),
    ],
)
def test_a_bad_entry_is_refused_when_the_settings_are_made(monkeypatch, name, value, says):
    monkeypatch.setenv(name, value)
    with pytest.raises(ValidationError, match=says):
        Settings()


def test_an_open_server_on_a_real_redis_is_the_apis_refusal_not_the_workers():
    settings = Settings(redis_url="redis://127.0.0.1:6379/0")  # a worker needs no API keys
    with pytest.raises(ValueError, match="MESHTEX_ALLOW_INSECURE"):
        settings.check_safety()
    Settings(redis_url="redis://127.0.0.1:6379/0", allow_insecure=True).check_safety()


def test_the_memory_budget_reads_bytes_sizes_and_auto(monkeypatch):
    from engine.chunks import MemoryBudget

    assert Settings().memory_budget == "auto"
    monkeypatch.setenv("MESHTEX_MEMORY_BUDGET", "12GiB")
    settings = Settings()
    assert MemoryBudget.for_device("cpu", settings.memory_budget).limit == 12 * 2**30
    monkeypatch.setenv("MESHTEX_MEMORY_BUDGET", str(8 * 2**30))
    assert MemoryBudget.for_device("cpu", Settings().memory_budget).limit == 8 * 2**30
