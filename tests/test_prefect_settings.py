"""Prefect settings the project relies on, as a fresh process resolves them."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
KEY = "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS"
PRINT = "from prefect.settings import get_current_settings as g; print(g().server.ephemeral.startup_timeout_seconds)"


def _timeout(code: str, cwd: Path, **env) -> int:
    base = {k: v for k, v in os.environ.items() if k != KEY and not k.startswith("PREFECT_")}
    out = subprocess.run([sys.executable, "-c", code], cwd=cwd, env={**base, "DO_NOT_TRACK": "1", **env},
                         capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("where", ["repository root", "another folder"])
def test_the_temporary_server_gets_two_minutes_to_start(where, tmp_path):
    """Library and CLI runs start a temporary Prefect server; its cold start takes 20-30 s here and
    longer on a loaded machine, which Prefect's default of 20 s turned into a failed run (seen
    2026-12-18: 'Timed out while attempting to connect to ephemeral Prefect API server')."""
    cwd = ROOT if where == "repository root" else tmp_path
    assert _timeout(f"import flows; {PRINT}", cwd) >= 120
    if where == "repository root":  # prefect.toml alone, for `prefect` commands run there
        assert _timeout(PRINT, cwd) >= 120


def test_a_users_own_startup_timeout_wins(tmp_path):
    assert _timeout(f"import flows; {PRINT}", tmp_path, **{KEY: "45"}) == 45
