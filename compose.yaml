# A department server: the lab and a PostgreSQL database for its library.
#   EXPERTPID_INSTRUCTOR_TOKEN=$(openssl rand -hex 16) POSTGRES_PASSWORD=... docker compose up -d
# The page is then on http://<server>:8000/ (EXPERTPID_PUBLISH_PORT to change it).
#
# A course larger than one server (docs/teaching.md, "Several replicas"): the `replicas`
# profile runs three replicas of the app on the one database behind nginx, which sends every
# request and websocket of a session to the replica that holds it:
#   EXPERTPID_CLIENT_SECRET=$(openssl rand -hex 32) ... docker compose --profile replicas up -d nginx
# The page is then on http://<server>:8080/ (EXPERTPID_NGINX_PORT).
x-replica: &replica
  image: expertpid:latest
  restart: unless-stopped
  profiles: [replicas]
  depends_on:
    db:
      condition: service_healthy
  networks: [lab]
x-replica-env: &replica-env
  EXPERTPID_DB_URL: postgresql://expertpid:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@db:5432/expertpid
  EXPERTPID_INSTRUCTOR_TOKEN: ${EXPERTPID_INSTRUCTOR_TOKEN:?set EXPERTPID_INSTRUCTOR_TOKEN}
  # one key for every replica's client cookies, and the replicas in nginx's upstream order
  EXPERTPID_CLIENT_SECRET: ${EXPERTPID_CLIENT_SECRET:?set EXPERTPID_CLIENT_SECRET (the same on every replica)}
  EXPERTPID_REPLICA_URLS: http://app1:8000,http://app2:8000,http://app3:8000
  EXPERTPID_TRUSTED_PROXIES: 172.28.0.10          # nginx, below
  EXPERTPID_MAX_SESSIONS: ${EXPERTPID_MAX_SESSIONS:-64}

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
      # a reverse proxy in front: its address, whose X-Forwarded-For is then believed
      EXPERTPID_TRUSTED_PROXIES: ${EXPERTPID_TRUSTED_PROXIES:-}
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
    networks: [default, lab]

  app1:
    <<: *replica
    build:
      context: .
      args:
        BASE: ${BASE:-python:3.11-slim}
    environment:
      <<: *replica-env
      EXPERTPID_REPLICA_INDEX: "0"
  app2:
    <<: *replica
    environment:
      <<: *replica-env
      EXPERTPID_REPLICA_INDEX: "1"
  app3:
    <<: *replica
    environment:
      <<: *replica-env
      EXPERTPID_REPLICA_INDEX: "2"

  nginx:
    image: nginx:1.27
    restart: unless-stopped
    profiles: [replicas]
    ports:
      - "${EXPERTPID_NGINX_PORT:-8080}:80"
    environment:
      # filled into the template by the image's envsubst (nginx's own $variables are kept)
      EXPERTPID_NGINX_LISTEN: "80"
      EXPERTPID_REPLICA_SERVERS: "server app1:8000 max_fails=0; server app2:8000 max_fails=0; server app3:8000 max_fails=0;"
    volumes:
      - ./nginx/expertpid.conf.template:/etc/nginx/templates/expertpid.conf.template:ro
    depends_on: [app1, app2, app3]
    networks:
      lab:
        ipv4_address: 172.28.0.10

networks:
  lab:
    ipam:
      config:
        - subnet: 172.28.0.0/16

volumes:
  app-data:
  db-data:
