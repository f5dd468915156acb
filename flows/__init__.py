"""Prefect flows: ``annotate`` (a dataset run) and its per-video subflow."""

import os

# Library and CLI runs without PREFECT_API_URL start a temporary Prefect server. Its cold start takes
# 20-30 s on a 2-core machine and longer under load, and Prefect's default wait of 20 s then fails
# the run. Set before prefect is first imported (it reads its settings then); a user's value wins.
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")

# The server writes task-run events in batches (at least once a second) instead of one write per
# event: on SQLite those small writes collide with the insert of the next flow or task run, which
# the server answers with 503 and Prefect's client with a ~2 s back-off (a cached dataset run:
# 2.2-2.7 s per video before, 0.3 s after; bench/prefect_pause.py). Temporary servers inherit
# these; prefect.toml sets the same for `prefect server start` in the repository root. A whole
# number of seconds: Prefect truncates the interval to an int, and 0 is a busy loop.
for _name, _value in (("BATCH_SIZE", "100"), ("READ_BATCH_SIZE", "100"), ("FLUSH_INTERVAL", "1")):
    os.environ.setdefault(f"PREFECT_SERVER_SERVICES_TASK_RUN_RECORDER_{_name}", _value)
del _name, _value
