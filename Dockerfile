# Semantic Bodies service image. Build: docker build -t semantic-bodies .   (or podman build)
# Two stages: `build` makes everything with the project's own make targets (venv with the trainer,
# MakeHuman assets, the default model, the Studio's vendored files); the runtime stage gets only
# what serving needs: a venv of the main dependencies (no pytest, matplotlib, onnx, scikit-learn),
# the parsed asset cache without the morph targets only training reads (not the wheel it was read
# from), the model without PCA components it does not use (tools/serving_data.py), and the source.
# The dependency layers come before the sources, so a rebuild after a code change reuses them.
# CI builds it with podman on a debootstrapped Debian bookworm base (.ci/image.sh).
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
# HOST_CA: a CA bundle for pip and npm behind a TLS-inspecting proxy (CI passes the host's).
ARG HOST_CA=
# TRAIN_ARGS: `bodies train` options (CI trains a small model for its smoke test; default: the full one).
ARG TRAIN_ARGS=
RUN apt-get update && apt-get install -y --no-install-recommends make nodejs npm ca-certificates \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
ENV BODIES_CACHE=/app/.cache/semantic-bodies PIP_DISABLE_PIP_VERSION_CHECK=1
COPY pyproject.toml ./
# The dependencies: the trainer's venv (main + train extras) and the runtime venv (main only, without
# test suites, C/Cython sources, headers, type stubs, and onnxruntime's model-conversion tooling:
# nothing a running server reads; 20 MB of the 600 MB budget).
RUN if [ -n "$HOST_CA" ]; then export PIP_CERT="$HOST_CA"; fi \
    && python3 -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
open('/tmp/main.txt', 'w').write('\n'.join(p['dependencies'])); \
open('/tmp/train.txt', 'w').write('\n'.join(p['optional-dependencies']['train']))" \
    && python3 -m venv .venv && .venv/bin/pip install -q -r /tmp/main.txt -r /tmp/train.txt \
    && python3 -m venv /opt/runtime && /opt/runtime/bin/pip install -q --no-compile -r /tmp/main.txt \
    && /opt/runtime/bin/pip uninstall -y -q pip setuptools \
    && find /opt/runtime -depth -name tests -path '*site-packages/*' -exec rm -rf {} + \
    && find /opt/runtime/lib -path '*site-packages/*' \( -name '*.pyx' -o -name '*.pxd' -o -name '*.pyi' \
       -o -name '*.c' -o -name '*.cpp' -o -name '*.h' -o -name '*.hpp' \) -delete \
    && rm -rf /opt/runtime/lib/python3*/site-packages/onnxruntime/transformers \
       /opt/runtime/lib/python3*/site-packages/onnxruntime/quantization /opt/runtime/lib/python3*/site-packages/onnxruntime/tools
COPY package.json package-lock.json ./
RUN if [ -n "$HOST_CA" ]; then export NODE_EXTRA_CA_CERTS="$HOST_CA"; fi \
    && npm install --no-audit --no-fund --silent && touch node_modules/.installed
COPY README.md Makefile ./
COPY service ./service
COPY tools/build_studio.py tools/serving_data.py ./tools/
COPY model_store ./model_store
# The project itself (deps already in), the assets, the Studio's files, the model unless given.
RUN if [ -n "$HOST_CA" ]; then export PIP_CERT="$HOST_CA"; fi \
    && .venv/bin/pip install -q --no-deps -e . && touch .venv/.installed \
    && make assets studio \
    && (test -f model_store/default/manifest.json || .venv/bin/bodies train --out model_store/default $TRAIN_ARGS) \
    && rm -rf model_store/default/.stages model_store/default/figures \
    && /opt/runtime/bin/python -m compileall -q -j 0 /opt/runtime service >/dev/null \
    && cache=$(ls .cache/semantic-bodies/makehuman-*.npz) \
    && .venv/bin/python tools/serving_data.py model_store/default "$cache" "/app/runtime-cache/$(basename "$cache")"

FROM ${BASE_IMAGE}
RUN useradd --create-home --uid 10001 bodies
WORKDIR /app
ENV BODIES_CACHE=/app/.cache/semantic-bodies BODIES_DATA=/data PATH=/opt/runtime/bin:$PATH PYTHONPATH=/app \
    WORKERS=2 PORT=8000
COPY --from=build /opt/runtime /opt/runtime
COPY --from=build /app/service ./service
COPY --from=build /app/model_store/default ./model_store/default
COPY --from=build --chown=bodies /app/runtime-cache ./.cache/semantic-bodies
RUN mkdir -p /data && chown bodies /data
USER bodies
VOLUME /data
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=3s --start-period=30s \
  CMD python -c "import urllib.request,os; urllib.request.urlopen(f'http://127.0.0.1:{os.environ[\"PORT\"]}/readyz', timeout=2)"
CMD ["sh", "-c", "exec python -m service serve --host 0.0.0.0 --port $PORT --workers $WORKERS --model model_store/default"]
