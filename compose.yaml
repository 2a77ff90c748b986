# cptrl as a set of processes on one PostgreSQL database: a load balancer, two API replicas
# (`serve --workers 0`) and two worker processes (`cptrl worker`), one process per container,
# configured by environment. Start it with
#
#     CPTRL_TOKEN=change-me docker compose up --build
#
# and use http://localhost:8080 as you would one `cptrl serve`. Scale either role with
# `docker compose up --scale worker=4`: workers claim jobs, and chunks of one evaluation, under
# leases, so any of them can be killed and another takes its work over. The pieces map onto
# Kubernetes one to one: `api` is a Deployment behind a Service (liveness `GET /livez`,
# readiness `GET /readyz`, which fails while the database does not answer), `worker` a
# Deployment with no Service, `postgres` your managed database, and the environment a ConfigMap
# and a Secret.

x-cptrl: &cptrl
  build: .
  image: cptrl:latest
  restart: unless-stopped
  environment: &cptrl-env
    CPTRL_DB: postgres://cptrl:cptrl@postgres:5432/cptrl
    CPTRL_TOKEN: ${CPTRL_TOKEN:?set CPTRL_TOKEN to the bearer token clients will send}
    RUST_LOG: info
  depends_on:
    postgres:
      condition: service_healthy

services:
  postgres:
    image: postgres:15-bookworm
    restart: unless-stopped
    environment:
      POSTGRES_USER: cptrl
      POSTGRES_PASSWORD: cptrl
      POSTGRES_DB: cptrl
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "cptrl", "-d", "cptrl"]
      interval: 2s
      timeout: 2s
      retries: 30

  # API replicas: no workers, so a request never waits behind a training job on its own cores.
  api:
    <<: *cptrl
    command: ["serve", "--workers", "0"]
    deploy:
      replicas: 2
    healthcheck:
      test: ["CMD", "cptrl", "healthcheck"]
      interval: 10s
      timeout: 5s
      start_period: 30s

  # Workers: no HTTP, so the image's HTTP healthcheck does not apply; a worker that dies is
  # restarted, and its jobs are taken over by the others when their leases run out.
  worker:
    <<: *cptrl
    command: ["worker"]
    environment:
      <<: *cptrl-env
      CPTRL_WORKERS: "2"
    deploy:
      replicas: 2
    healthcheck:
      disable: true

  lb:
    image: nginx:1.27-bookworm
    restart: unless-stopped
    ports:
      - "8080:8080"
    configs:
      - source: nginx
        target: /etc/nginx/conf.d/default.conf
    depends_on:
      - api

configs:
  nginx:
    content: |
      upstream cptrl_api {
          server api:8080 max_fails=1 fail_timeout=5s;
      }
      server {
          listen 8080;
          client_max_body_size 64m;
          location / {
              proxy_pass http://cptrl_api;
              proxy_http_version 1.1;
              proxy_set_header Host $$host;
              # Job event streams (server-sent events) pass through as they come.
              proxy_buffering off;
              proxy_read_timeout 1h;
          }
      }

volumes:
  pgdata: {}
