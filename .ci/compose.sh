#!/usr/bin/env bash
# CI: compose.yaml brought up as users would (2 API replicas, PostgreSQL job store, a Dask scheduler
# and 2 workers, one shared data volume), with the image .ci/image.sh built, and smoke-tested: keys
# enforced, a body made on one replica, its animation queued on the other, run on a Dask worker,
# polled and fetched through the first. podman-compose (PyPI) drives podman (set up by
# .ci/podman-env.sh). PostgreSQL is built on the Debian base (.ci/postgres): Docker Hub is not
# reachable here; users get postgres:15.
set -euo pipefail
cd "$(dirname "$0")/.."
. .ci/podman-env.sh
PROJECT=sbci
started=$(date +%s)
say() { echo "compose: $* ($(($(date +%s) - started)) s)"; }

[ -x "$CACHE/compose-venv/bin/podman-compose" ] || {
  python3 -m venv "$CACHE/compose-venv" && "$CACHE/compose-venv/bin/pip" install -q podman-compose==1.2.0; }
podman build --isolation=chroot --format docker -q -t localhost/sb-postgres:15 --build-arg BASE_IMAGE="$BASE" \
  .ci/postgres >/dev/null
podman tag "$IMAGE" localhost/semantic-bodies:latest  # the name compose.yaml gives it
work=$(mktemp -d)
KEY=ci-compose-$RANDOM$RANDOM
echo "ci:$(printf %s "$KEY" | sha256sum | cut -d' ' -f1)" >"$work/api-keys"
export SB_CI_KEYS_FILE="$work/api-keys"
compose() { "$CACHE/compose-venv/bin/podman-compose" -p "$PROJECT" -f compose.yaml -f .ci/compose.ci.yaml "$@"; }
cleanup() {
  local rc=$?
  [ "$rc" = 0 ] || for c in api-1_1 api-2_1 dask-worker_1 dask-worker_2 postgres_1; do
    echo "--- $c"; podman logs --tail 20 "${PROJECT}_$c" 2>&1 | cut -c1-400; done
  local anonymous
  anonymous=$(podman ps -aq --filter "label=io.podman.compose.project=$PROJECT" |
    xargs -r podman inspect --format '{{range .Mounts}}{{if eq .Type "volume"}}{{.Name}} {{end}}{{end}}' 2>/dev/null || true)
  compose down -v >/dev/null 2>&1 || true
  for v in $anonymous; do podman volume rm -f "$v" >/dev/null 2>&1 || true; done  # e.g. the scheduler's /data
  rm -rf "$work"
  exit "$rc"
}
trap cleanup EXIT
compose down -v >/dev/null 2>&1 || true  # a stack left by an interrupted run
compose up -d --no-build >"$work/up.log" 2>&1 || { cat "$work/up.log"; exit 1; }
say "stack up: $(podman ps --filter "label=io.podman.compose.project=$PROJECT" --format '{{.Names}}' | tr '\n' ' ')"

A=http://127.0.0.1:8001 B=http://127.0.0.1:8002 AUTH="Authorization: Bearer $KEY"
# A replica is ready when each of its uvicorn workers has loaded the model: they load on their own
# and share the port, so one 200 can come from one worker while the other still answers 503 (the
# model is loading). Ten answers of 200 in a row leave a loading worker unseen once in a thousand.
for url in $A $B; do
  ok=0
  for _ in $(seq 600); do
    if curl -sf "$url/readyz" >/dev/null; then ok=$((ok + 1)); [ "$ok" -ge 10 ] && break
    else ok=0; sleep 0.2; fi
  done
  [ "$ok" -ge 10 ] || {
    # What the replica answered (its code and body, or curl's error: a refused port is podman's
    # forwarding, a 503 the replica's own state) and where podman says the port goes.
    echo "compose: $url not ready after 120 s: $(curl -sS -m 5 -w ' (HTTP %{http_code})' "$url/readyz" 2>&1 | head -c 600)"
    podman ps --filter "label=io.podman.compose.project=$PROJECT" --format '{{.Names}} {{.Status}} {{.Ports}}'
    exit 1; }
done
say "both replicas ready"
field() { python3 -c "import json, sys; print(json.load(sys.stdin)[sys.argv[1]])" "$1"; }

[ "$(curl -s -o /dev/null -w '%{http_code}' "$A/model")" = 401 ] || { echo "compose: /model without a key"; exit 1; }
id=$(curl -sf -X POST "$A/bodies" -H "$AUTH" -H 'Content-Type: application/json' \
  -d '{"measurements": {"height": 172, "weight": 70}}' | field id)
curl -sf "$B/bodies/$id.glb" -H "$AUTH" -o "$work/body.glb" && [ "$(head -c 4 "$work/body.glb")" = glTF ]
job=$(curl -sf -X POST "$B/bodies/$id/animations" -H "$AUTH" -H 'Content-Type: application/json' \
  -d '{"clip": "walk"}' | field job_id)
status=queued
for _ in $(seq 600); do
  status=$(curl -sf "$A/jobs/$job" -H "$AUTH" | field status)
  [ "$status" = done ] || [ "$status" = failed ] && break
  sleep 0.2
done
[ "$status" = done ] || { curl -s "$A/jobs/$job" -H "$AUTH"; echo; echo "compose: job $status"; exit 1; }
curl -sf "$A/animations/$job.glb" -H "$AUTH" -o "$work/walk.glb" && [ "$(head -c 4 "$work/walk.glb")" = glTF ]
say "body $id made on api-1, its animation $job queued on api-2, polled and fetched on api-1"

# The job ran on the cluster: a Dask worker executed it (each worker's count of executed tasks).
executed=$(podman exec "${PROJECT}_dask-scheduler_1" python -c "
from distributed import Client
counts = Client('tcp://127.0.0.1:8786', timeout=10).run(lambda dask_worker: dask_worker.state.executed_count)
print(len(counts), sum(counts.values()))
")
read -r workers tasks <<<"$executed"
[ "$workers" = 2 ] && [ "$tasks" -ge 1 ] || { echo "compose: $workers Dask workers executed $tasks tasks"; exit 1; }
say "2 Dask workers up, $tasks task(s) executed on them; CI step $(($(date +%s) - started)) s"
