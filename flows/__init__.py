"""Prefect flows: ``annotate`` (a dataset run) and its per-video subflow."""

import os

# Library and CLI runs without PREFECT_API_URL start a temporary Prefect server. Its cold start takes
# 20-30 s on a 2-core machine and longer under load, and Prefect's default wait of 20 s then fails
# the run. Set before prefect is first imported (it reads its settings then); a user's value wins.
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
