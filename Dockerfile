# The lab as one image: `docker build -t expertpid .`, then
#   docker run -d -p 8000:8000 -v expertpid-data:/data -e EXPERTPID_INSTRUCTOR_TOKEN=... expertpid
# The base is a build argument, so that a stand-in can be used where no registry is at hand
# (--build-arg BASE=local/python-base); it needs python3 with venv and pip.
ARG BASE=python:3.11-slim

# --- build: the dependencies and the project (editable, so that the app finds the files
# beside its source: exercises/, and the page's static/ and docs/) in a virtual environment
FROM ${BASE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1
RUN python3 -m venv /opt/expertpid/venv
WORKDIR /opt/expertpid/src
COPY pyproject.toml README.md ./
COPY sim sim
COPY kb kb
COPY app app
RUN /opt/expertpid/venv/bin/pip install --no-cache-dir -e .

# --- run: the environment and the source, a non-root user, data on a volume ---------------
FROM ${BASE}
ENV PATH=/opt/expertpid/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    EXPERTPID_HOST=0.0.0.0 \
    EXPERTPID_PORT=8000 \
    EXPERTPID_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/var/cache/expertpid/numba
COPY --from=build /opt/expertpid /opt/expertpid
WORKDIR /opt/expertpid/src
COPY exercises exercises
COPY docs docs
COPY static static
RUN mkdir -p /data /var/cache/expertpid/numba \
    && chown -R 10001:10001 /data /var/cache/expertpid
USER 10001:10001
# Compile the simulation's kernels once, into the image's numba cache, so that a container
# serves its first request without a minute of compiling (recompiled only on another CPU).
RUN python3 -c "from app.main import warm_up; warm_up(0.02)"
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python3", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('EXPERTPID_PORT', '8000') + '/api/health', timeout=4)"]
CMD ["expertpid", "serve"]
