# Sourced by the stack scripts: where the local Prefect stack lives and how to reach it.
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export ANTHROTAP_HOME="$ROOT"
export PREFECT_HOME="${PREFECT_HOME:-$ROOT/.prefect}"
export ANTHROTAP_PREFECT_PORT="${ANTHROTAP_PREFECT_PORT:-4200}"
export PREFECT_API_URL="http://127.0.0.1:${ANTHROTAP_PREFECT_PORT}/api"
export PREFECT_SERVER_ANALYTICS_ENABLED=false
export DO_NOT_TRACK=1
RUN_DIR="$PREFECT_HOME/run"
POOL=anthrotap-local
mkdir -p "$RUN_DIR"
