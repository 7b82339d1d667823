# A department server: the lab and a PostgreSQL database for its library.
#   EXPERTPID_INSTRUCTOR_TOKEN=$(openssl rand -hex 16) POSTGRES_PASSWORD=... docker compose up -d
# The page is then on http://<server>:8000/ (EXPERTPID_PUBLISH_PORT to change it).
services:
  app:
    build:
      context: .
      args:
        BASE: ${BASE:-python:3.11-slim}
    image: expertpid:latest
    restart: unless-stopped
    ports:
      - "${EXPERTPID_PUBLISH_PORT:-8000}:8000"
    environment:
      EXPERTPID_DB_URL: postgresql://expertpid:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@db:5432/expertpid
      EXPERTPID_INSTRUCTOR_TOKEN: ${EXPERTPID_INSTRUCTOR_TOKEN:?set EXPERTPID_INSTRUCTOR_TOKEN}
      EXPERTPID_ROOT_PATH: ${EXPERTPID_ROOT_PATH:-}
      EXPERTPID_MAX_SESSIONS: ${EXPERTPID_MAX_SESSIONS:-64}
      # a reverse proxy in front, on this compose network: trust its X-Forwarded-For
      FORWARDED_ALLOW_IPS: ${FORWARDED_ALLOW_IPS:-127.0.0.1}
    volumes:
      - app-data:/data
    depends_on:
      db:
        condition: service_healthy

  db:
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: expertpid
      POSTGRES_DB: expertpid
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
    volumes:
      - db-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U expertpid -d expertpid"]
      interval: 5s
      timeout: 5s
      retries: 10

volumes:
  app-data:
  db-data:
