# The gateway and its PostgreSQL. Secrets come from the environment (or an .env file beside
# this one) and have no defaults: compose refuses to start without them.
#   POSTGRES_PASSWORD=... LIDAR_IPS_SECRET_KEY=... docker compose up -d
#   docker compose run --rm gateway admin create-key --role admin     # the first key
# The API is published on the host's loopback only; put a TLS reverse proxy in front of it
# for other machines (docs/deployment.md, "TLS"). Nodes connect to that proxy with wss://.
# Validate without an engine: check-jsonschema --builtin-schema vendor.compose-spec docker-compose.yml
name: lidar-ips
x-gateway-env: &gateway-env
  LIDAR_IPS_DATABASE_URL: postgresql://lidar:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@db:5432/lidar
  LIDAR_IPS_SECRET_KEY: ${LIDAR_IPS_SECRET_KEY:?set LIDAR_IPS_SECRET_KEY (32+ random characters)}
  LIDAR_IPS_LOG_LEVEL: info
services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: lidar
      POSTGRES_DB: lidar
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U lidar -d lidar"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped
  migrate:
    build: .
    image: lidar-ips:latest
    command: ["db", "upgrade"]
    environment: *gateway-env
    depends_on:
      db:
        condition: service_healthy
  gateway:
    image: lidar-ips:latest
    command: ["serve"]
    environment: *gateway-env
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - gatewaydata:/data
    depends_on:
      db:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status != 200)"]
      interval: 10s
      timeout: 3s
      start_period: 20s
      retries: 3
    stop_grace_period: 30s
    restart: unless-stopped
volumes:
  pgdata: {}
  gatewaydata: {}
