# A zenoh router from the eclipse-zenoh Python package, for where the official zenohd image
# (compose.yaml's default ROUTER_IMAGE) cannot be pulled. Same command line as zenohd:
#
#   podman build -f docker/router.Dockerfile --build-arg BASE_IMAGE=... -t forethought-router .
#   podman run --network host forethought-router --config /etc/zenoh/zenohd.json5 --listen tcp/127.0.0.1:7447
#
# The zenoh version is the one the service is tested with (compose.yaml pins zenohd's the same).

ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG ZENOH_VERSION=1.10.2
ARG PIP_CERT
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1

RUN python3 -m venv /opt/venv \
    && /opt/venv/bin/pip install "eclipse-zenoh==${ZENOH_VERSION}" \
    && useradd --system --uid 10002 zenoh
COPY docker/zenoh_router.py /opt/router/zenoh_router.py
COPY docker/zenohd.json5 /etc/zenoh/zenohd.json5

USER zenoh
ENTRYPOINT ["/opt/venv/bin/python", "/opt/router/zenoh_router.py"]
CMD ["--config", "/etc/zenoh/zenohd.json5"]
