"""Prefect settings the project relies on, as a fresh process resolves them."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
KEY = "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS"
PRINT = "from prefect.settings import get_current_settings as g; print(g().server.ephemeral.startup_timeout_seconds)"


def _printed(code: str, cwd: Path, **env) -> str:
    base = {k: v for k, v in os.environ.items() if k != KEY and not k.startswith("PREFECT_")}
    out = subprocess.run([sys.executable, "-c", code], cwd=cwd, env={**base, "DO_NOT_TRACK": "1", **env},
                         capture_output=True, text=True, check=True)
    return out.stdout.strip().splitlines()[-1]


def _timeout(code: str, cwd: Path, **env) -> int:
    return int(_printed(code, cwd, **env))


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


RECORDER = ("from prefect.settings import get_current_settings as g; s = g().server.services.task_run_recorder; "
            "print(s.batch_size, s.read_batch_size, repr(s.flush_interval))")


@pytest.mark.parametrize("where", ["repository root", "another folder"])
def test_the_server_writes_task_runs_in_batches_each_whole_second(where, tmp_path):
    """One database write per task-run event (Prefect's default) collides on SQLite with the next
    flow run's insert: 503 and a ~2 s back-off in the client, in 6-8 of the 8 videos of a cached
    dataset run (bench/prefect_pause.py). Batches remove it. The flush interval must be a whole
    number of seconds: Prefect's recorder sleeps int(interval), so 0.5 is a busy loop (measured:
    an idle server at 100% of a core)."""
    cwd = ROOT if where == "repository root" else tmp_path
    codes = [f"import flows; {RECORDER}"] + ([RECORDER] if where == "repository root" else [])  # prefect.toml alone
    for code in codes:
        batch, read_batch, interval = _printed(code, cwd).split()
        assert int(batch) >= 50 and int(read_batch) >= 50
        assert float(interval) >= 1 and float(interval) == int(float(interval))


def test_a_users_own_recorder_settings_win(tmp_path):
    env = {"PREFECT_SERVER_SERVICES_TASK_RUN_RECORDER_BATCH_SIZE": "1",
           "PREFECT_SERVER_SERVICES_TASK_RUN_RECORDER_FLUSH_INTERVAL": "3"}
    assert _printed(f"import flows; {RECORDER}", tmp_path, **env).split() == ["1", "100", "3.0"]
