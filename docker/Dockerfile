# The Forethought service: HTTP (8000) and zenoh (7447), CPU-only torch, non-root.
#
#   docker build -f docker/Dockerfile -t forethought .
#   docker run -p 8000:8000 -p 7447:7447 forethought
#
# The default scenarios answer as soon as /readyz is 200; their trained models are shipped in the
# package (service/forethought/server/defaults/); a missing one is trained at start-up into
# FORETHOUGHT_HOME (a volume), which the start period of the healthcheck allows for.
# tests/server/test_entrypoint.py runs the ENTRYPOINT below, exactly, and waits for readiness.

FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/forethought

# CPU torch first, pinned, from PyTorch's CPU index: never a CUDA build.
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch==2.13.0"

COPY client/ client/
COPY pyproject.toml README.md* ./
COPY service/ service/
RUN pip install ./client . \
    && useradd --system --uid 10001 --create-home --home-dir /home/forethought forethought \
    && mkdir -p /var/lib/forethought \
    && chown forethought:forethought /var/lib/forethought

USER forethought

# Listen on every interface inside the container; publish the ports you want outside.
ENV FORETHOUGHT_HOME=/var/lib/forethought \
    FORETHOUGHT_HTTP_HOST=0.0.0.0 \
    FORETHOUGHT_HTTP_PORT=8000 \
    FORETHOUGHT_ZENOH_LISTEN='["tcp/0.0.0.0:7447"]'

VOLUME ["/var/lib/forethought"]
EXPOSE 8000 7447

HEALTHCHECK --interval=10s --timeout=5s --start-period=600s --retries=3 \
    CMD ["python", "-m", "forethought.server.healthcheck"]

ENTRYPOINT ["forethought", "serve"]
CMD []
