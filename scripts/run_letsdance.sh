#!/usr/bin/env bash
# The main job: bring the stack up, run the letsdance deployment on the bundled sample and wait.
set -euo pipefail
source "$(dirname "$0")/stack_env.sh"
cd "$ROOT"
bash scripts/stack_up.sh
.venv/bin/prefect deployment run annotate/letsdance --watch "$@"
echo "outputs: $ROOT/outputs/letsdance (labels/, videos/, overlays/, meshes/, summary.json)"
echo "Prefect UI: http://127.0.0.1:${ANTHROTAP_PREFECT_PORT}/runs  (stop the stack: bash scripts/stack_down.sh)"
