# CI override of compose.yaml (.ci/compose.sh): the images CI built locally (these machines reach
# Debian's archive but not Docker Hub), and the API keys file CI writes.
services:
  postgres:
    image: localhost/sb-postgres:15
secrets:
  api-keys:
    file: ${SB_CI_KEYS_FILE}
