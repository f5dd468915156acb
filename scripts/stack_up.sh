#!/usr/bin/env bash
# Bring up the local stack: Prefect server (127.0.0.1, SQLite, analytics off), the process work
# pool, the letsdance deployment and a worker. Idempotent; PIDs in .prefect/run/. Down: stack_down.sh
# The server reads prefect.toml here: it writes task runs in batches, which removes SQLite's 503 replies
# and Prefect's 2 s back-offs from re-runs (docs/orchestration.md). To keep its records in PostgreSQL
# instead, export PREFECT_API_DATABASE_CONNECTION_URL=postgresql+asyncpg://... first.
set -euo pipefail
source "$(dirname "$0")/stack_env.sh"
cd "$ROOT"
PREFECT=.venv/bin/prefect
alive() { [ -f "$RUN_DIR/$1.pid" ] && kill -0 "$(cat "$RUN_DIR/$1.pid")" 2>/dev/null; }
if ! alive server; then
  nohup $PREFECT server start --host 127.0.0.1 --port "$ANTHROTAP_PREFECT_PORT" >"$RUN_DIR/server.log" 2>&1 &
  echo $! >"$RUN_DIR/server.pid"
fi
for _ in $(seq 1 180); do  # a cold start takes 20-30 s here
  if .venv/bin/python -c "import urllib.request,sys; urllib.request.urlopen(sys.argv[1] + '/health', timeout=2)" \
      "$PREFECT_API_URL" 2>/dev/null; then break; fi
  alive server || { echo "Prefect server exited; see $RUN_DIR/server.log" >&2; tail -20 "$RUN_DIR/server.log" >&2; exit 1; }
  sleep 1
done
.venv/bin/python -c "import urllib.request,sys; urllib.request.urlopen(sys.argv[1] + '/health', timeout=2)" "$PREFECT_API_URL" \
  || { echo "Prefect server not healthy after 180 s; see $RUN_DIR/server.log" >&2; exit 1; }
$PREFECT --no-prompt work-pool inspect "$POOL" >/dev/null 2>&1 || $PREFECT --no-prompt work-pool create "$POOL" --type process >/dev/null
$PREFECT --no-prompt deploy --all >"$RUN_DIR/deploy.log" 2>&1 || { cat "$RUN_DIR/deploy.log" >&2; exit 1; }
if ! alive worker; then
  nohup $PREFECT worker start --pool "$POOL" --limit 1 >"$RUN_DIR/worker.log" 2>&1 &
  echo $! >"$RUN_DIR/worker.pid"
fi
echo "Prefect UI: http://127.0.0.1:${ANTHROTAP_PREFECT_PORT}  (server pid $(cat "$RUN_DIR/server.pid"), worker pid $(cat "$RUN_DIR/worker.pid"))"
