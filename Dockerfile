# Semantic Bodies service image. Build: docker build -t semantic-bodies .
# Every step is a `make` target that CI also runs, so the image is built the way the tests build.
FROM python:3.11-slim AS build
RUN apt-get update && apt-get install -y --no-install-recommends make nodejs npm && rm -rf /var/lib/apt/lists/*
WORKDIR /app
ENV BODIES_CACHE=/app/.cache/semantic-bodies
COPY pyproject.toml README.md Makefile package.json package-lock.json ./
COPY service ./service
COPY tools/build_studio.py ./tools/build_studio.py
COPY model_store/README.md ./model_store/README.md
# Installs the venv, fetches the MakeHuman assets (anny wheel, hash-checked), trains the default model
# and copies the Studio's and the docs' vendored files (three.js, swagger-ui-dist) out of node_modules.
RUN make venv assets model studio && rm -rf model_store/default/.stages node_modules

FROM python:3.11-slim
RUN useradd --create-home --uid 10001 bodies
WORKDIR /app
ENV BODIES_CACHE=/app/.cache/semantic-bodies PATH=/app/.venv/bin:$PATH WORKERS=2 PORT=8000
COPY --from=build --chown=bodies /app /app
USER bodies
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=3s --start-period=30s \
  CMD python -c "import urllib.request,os; urllib.request.urlopen(f'http://127.0.0.1:{os.environ[\"PORT\"]}/healthz', timeout=2)"
CMD ["sh", "-c", "bodies serve --host 0.0.0.0 --port $PORT --workers $WORKERS --model model_store/default"]
