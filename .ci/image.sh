#!/usr/bin/env bash
# CI: build the service image, start it, smoke-test it, report its size and the time taken.
#
# These machines have no Docker daemon, so the image is built with podman on a Debian bookworm
# base made by debootstrap (python3 + python3-venv), imported into podman once and cached under
# $SB_CI_CACHE with pip's, npm's and the MakeHuman assets' caches; podman's layer cache keeps the
# dependency layers between runs (the Dockerfile installs them before copying the sources). Then
# `podman run` starts it as users do (its own command, user and port; .ci/podman-env.sh) and curl
# probes it: /readyz within 10 s, a body (JSON and GLB), an animation.
set -euo pipefail
cd "$(dirname "$0")/.."
. .ci/podman-env.sh
PORT=${SB_CI_PORT:-18123}
MAX_MB=600
TRAIN_ARGS=${SB_CI_TRAIN_ARGS:---population 40 --samples 1200 --test-targets 60 --trees 4 --depth 8 --no-report}
started=$(date +%s)
say() { echo "image: $* ($(($(date +%s) - started)) s)"; }

mkdir -p "$CACHE/pip" "$CACHE/npm" "$CACHE/assets"

if ! podman image exists "$BASE"; then
  if [ ! -f "$CACHE/base.tar" ]; then
    rm -rf "$CACHE/root"
    debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$CACHE/root" \
      http://deb.debian.org/debian >"$CACHE/debootstrap.log"
    rm -rf "$CACHE/root/var/cache/apt/archives/"*.deb "$CACHE/root/var/lib/apt/lists/"* \
      "$CACHE/root/usr/share/"{doc,man,info,locale}/*  # 48 MB nobody reads in a container
    tar -C "$CACHE/root" -c . >"$CACHE/base.tar.part" && mv "$CACHE/base.tar.part" "$CACHE/base.tar"
    rm -rf "$CACHE/root"
  fi
  podman import "$CACHE/base.tar" "$BASE" >/dev/null
  say "base image $BASE ready"
fi

build() {
  podman build --isolation=chroot --format docker -q --build-arg BASE_IMAGE="$BASE" \
    --build-arg HOST_CA=/run/host-ca.crt --build-arg TRAIN_ARGS="$TRAIN_ARGS" \
    -v /etc/ssl/certs/ca-certificates.crt:/run/host-ca.crt:ro \
    -v "$CACHE/pip:/root/.cache/pip" -v "$CACHE/npm:/root/.npm" -v "$CACHE/assets:/app/.cache/semantic-bodies" \
    "$@" . >/dev/null
}
# The build stage is tagged so that its layers (the dependencies) outlive the prune below and the next
# run reuses them; the second build finds every build-stage layer cached.
build --target build -t "$IMAGE-build"
build -t "$IMAGE"
size_mb=$(( $(podman image inspect "$IMAGE" --format '{{.Size}}') / 1000000 ))
say "built $IMAGE: $size_mb MB"

name=sb-ci-smoke-$$  # a run of its own: a container left by a killed run never blocks this one
cleanup() {
  local rc=$?
  [ "$rc" = 0 ] || podman logs --tail 40 "$name" 2>&1 | cut -c1-400
  podman rm -f -v "$name" >/dev/null 2>&1 || true
  podman image prune -f >/dev/null 2>&1 || true  # layers of earlier builds (this one's are tagged)
  exit "$rc"
}
trap cleanup EXIT
t0=$(date +%s%N)
podman run -d --name "$name" -p "127.0.0.1:$PORT:8000" "$IMAGE" >/dev/null
url=http://127.0.0.1:$PORT
until curl -sf "$url/readyz" >/dev/null; do
  [ "$(podman inspect -f '{{.State.Running}}' "$name")" = true ] || { echo "image: the container exited"; exit 1; }
  [ $(( ($(date +%s%N) - t0) / 1000000 )) -gt 60000 ] && { echo "image: not ready after 60 s"; exit 1; }
  sleep 0.1
done
ready_ms=$(( ($(date +%s%N) - t0) / 1000000 ))
say "ready in ${ready_ms} ms"

body=$(curl -sf -X POST "$url/bodies" -H 'Content-Type: application/json' -d '{"measurements": {"height": 180}}')
id=$(echo "$body" | python3 -c 'import json, sys; print(json.load(sys.stdin)["id"])')
curl -sf "$url/bodies/$id.glb" -o "$CACHE/body.glb" && [ "$(head -c 4 "$CACHE/body.glb")" = glTF ]
job=$(curl -sf -X POST "$url/bodies/$id/animations" -H 'Content-Type: application/json' -d '{"clip": "walk"}' |
  python3 -c 'import json, sys; print(json.load(sys.stdin)["job_id"])')
for _ in $(seq 600); do
  status=$(curl -sf "$url/jobs/$job" | python3 -c 'import json, sys; print(json.load(sys.stdin)["status"])')
  [ "$status" = done ] || [ "$status" = failed ] && break
  sleep 0.2
done
[ "$status" = done ] || { echo "image: animation $status"; exit 1; }
curl -sf "$url/animations/$job.glb" -o "$CACHE/walk.glb" && [ "$(head -c 4 "$CACHE/walk.glb")" = glTF ]
say "body $id and animation $job served"

echo "image: size ${size_mb} MB (limit ${MAX_MB}), ready in ${ready_ms} ms (limit 10000), CI step $(($(date +%s) - started)) s"
[ "$size_mb" -le "$MAX_MB" ] || { echo "image: over ${MAX_MB} MB"; exit 1; }
[ "$ready_ms" -le 10000 ] || { echo "image: not ready within 10 s"; exit 1; }
