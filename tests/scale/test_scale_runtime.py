"""Joining a Ray cluster: a loopback head keeps the driver on 127.0.0.1, and a head's token is
sent (Ray 2.60 sends it only with RAY_AUTH_MODE=token)."""

from __future__ import annotations

import os

import pytest

from ecoshift.scale.runtime import is_loopback, use_cluster_token


@pytest.mark.parametrize(
    "address, loop",
    [
        ("127.0.0.1:6379", True),
        ("localhost:6379", True),
        ("[::1]:6379", True),
        ("ray://127.0.0.1:10001", True),
        ("10.0.0.5:6379", False),
        ("head.cluster:6379", False),
    ],
)
def test_loopback_addresses(address, loop):
    assert is_loopback(address) is loop


def test_a_token_file_turns_token_mode_on(tmp_path, monkeypatch):
    monkeypatch.delenv("RAY_AUTH_MODE", raising=False)
    monkeypatch.delenv("RAY_AUTH_TOKEN", raising=False)
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(tmp_path / "none"))
    use_cluster_token()
    assert "RAY_AUTH_MODE" not in os.environ  # no token: nothing changes
    (tmp_path / "tok").write_text("x" * 64)
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(tmp_path / "tok"))
    use_cluster_token()
    assert os.environ["RAY_AUTH_MODE"] == "token"


def test_a_mode_the_user_chose_is_kept(tmp_path, monkeypatch):
    (tmp_path / "tok").write_text("x" * 64)
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(tmp_path / "tok"))
    monkeypatch.setenv("RAY_AUTH_MODE", "disabled")
    use_cluster_token()
    assert os.environ["RAY_AUTH_MODE"] == "disabled"
