# A production-shaped stack: 2 API replicas behind one published port range, job state in
# PostgreSQL (readable by every replica), results and uploads on one shared volume, and a Dask
# scheduler with 2 workers for dataset runs. `docker compose up --build` (or `podman compose`).
# Keys: put `name:sha256-hex` lines in ./secrets/api-keys (see README "Security").
x-api: &api
  build: .
  image: semantic-bodies:latest
  environment:
    BODIES_JOB_STORE: postgresql://bodies:bodies@postgres:5432/bodies
    BODIES_DATA: /data
    BODIES_API_KEYS_FILE: /run/secrets/api-keys
    BODIES_CORS_ORIGINS: ${BODIES_CORS_ORIGINS:-}
    BODIES_ANIMATION_WORKERS: "2"
    BODIES_SCHEDULER: tcp://dask-scheduler:8786
    WORKERS: "2"
  volumes:
    - bodies-data:/data
  secrets:
    - api-keys
  depends_on:
    postgres:
      condition: service_healthy
  restart: unless-stopped

services:
  api-1:
    <<: *api
    ports: ["8001:8000"]
  api-2:
    <<: *api
    ports: ["8002:8000"]

  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: bodies
      POSTGRES_PASSWORD: bodies
      POSTGRES_DB: bodies
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "bodies"]
      interval: 2s
      retries: 30
    restart: unless-stopped

  # Dataset runs and animation jobs on Dask (BODIES_SCHEDULER above): the same image (dask is a main dependency).
  dask-scheduler:
    image: semantic-bodies:latest
    command: ["dask", "scheduler", "--port", "8786"]
    restart: unless-stopped
  dask-worker:
    image: semantic-bodies:latest
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--nthreads", "1"]
    environment:
      BODIES_DATA: /data
      DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED: "False"  # see WORKER_ENV in service/datasets/executors.py
    volumes:
      - bodies-data:/data
    deploy:
      replicas: 2
    depends_on: [dask-scheduler]
    restart: unless-stopped

volumes:
  bodies-data:
  postgres-data:

secrets:
  api-keys:
    file: ./secrets/api-keys
