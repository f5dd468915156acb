#!/usr/bin/env bash
# Stop the worker (SIGINT, so it finishes cleanly) and the server started by stack_up.sh, by PID.
set -uo pipefail
source "$(dirname "$0")/stack_env.sh"
stop() {
  local name=$1 sig=$2 pidfile="$RUN_DIR/$1.pid"
  [ -f "$pidfile" ] || return 0
  local pid; pid=$(cat "$pidfile")
  if kill -0 "$pid" 2>/dev/null; then
    kill "-$sig" "$pid"
    for _ in $(seq 1 30); do kill -0 "$pid" 2>/dev/null || break; sleep 1; done
    kill -0 "$pid" 2>/dev/null && kill -TERM "$pid"
    echo "stopped $name (pid $pid)"
  fi
  rm -f "$pidfile"
}
stop worker INT
stop server TERM
