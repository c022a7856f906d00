# probebake on a small Ray cluster: `docker compose up --scale ray-worker=4`.
# The api submits bakes to the cluster through Ray Client; workers get the scene from Ray's object
# store, so only the api mounts the artifact volume.
name: probebake

x-image: &image
  image: probebake:latest
  build:
    context: .
    dockerfile: Dockerfile
  shm_size: 2gb  # Ray's object store lives in /dev/shm

services:
  ray-head:
    <<: *image
    command: >-
      ray start --head --port=6379 --ray-client-server-port=10001
      --dashboard-host=0.0.0.0 --disable-usage-stats --block
    ports:
      - "8265:8265"
    healthcheck:
      test: ["CMD", "ray", "health-check", "--address", "localhost:6379"]
      interval: 10s
      timeout: 5s
      retries: 12
      start_period: 20s

  ray-worker:
    <<: *image
    command: ["probebake", "worker", "--address", "ray-head:6379"]
    depends_on:
      ray-head:
        condition: service_healthy
    deploy:
      replicas: 2
    healthcheck:
      # the node is up while its raylet runs
      test: ["CMD", "python", "-c", "import pathlib,sys; sys.exit(not any(b'raylet' in p.read_bytes() for p in pathlib.Path('/proc').glob('[0-9]*/cmdline')))"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 20s

  api:
    <<: *image
    command: ["probebake", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
    environment:
      PROBEBAKE_DATA_DIR: /data
      PROBEBAKE_EXECUTOR: ray
      PROBEBAKE_RAY_ADDRESS: ray://ray-head:10001
      # bake actors on the cluster, one per CPU they may take: raise it with --scale ray-worker=N
      PROBEBAKE_WORKERS: ${PROBEBAKE_WORKERS:-4}
      PROBEBAKE_TOKENS: ${PROBEBAKE_TOKENS:-}
    ports:
      - "8000:8000"
    volumes:
      - artifacts:/data
    depends_on:
      ray-head:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:8000/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 15s

volumes:
  artifacts:
