# Sourced by .ci/image.sh and .ci/compose.sh: podman able to start containers on these machines.
# Its default runtime, crun, refuses them ("cgroups in hybrid mode not supported"), runc starts
# them; and podman's default open-files and processes limits (1048576, 4194304) are over what this
# sandbox lets a container set (setrlimit: Operation not permitted), so lower ones are named in a
# containers.conf of our own (used through CONTAINERS_CONF, the host's configuration untouched).
CACHE=${SB_CI_CACHE:-/var/cache/semantic-bodies-ci}
BASE=localhost/sb-base:bookworm
IMAGE=localhost/semantic-bodies:ci
if ! command -v podman >/dev/null || ! command -v debootstrap >/dev/null || ! command -v runc >/dev/null; then
  [ "$(id -u)" = 0 ] || { echo "ci: needs podman, runc and debootstrap (apt-get install -y podman runc debootstrap)"; exit 1; }
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman runc debootstrap curl >/dev/null
fi
mkdir -p "$CACHE"
export CONTAINERS_CONF="$CACHE/containers.conf"
cat >"$CONTAINERS_CONF" <<'CONF'
[containers]
default_ulimits = ["nofile=10000:10000", "nproc=30000:30000"]
[engine]
runtime = "runc"
CONF
