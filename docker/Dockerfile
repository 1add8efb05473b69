# The Forethought service: HTTP (8000) and zenoh (7447), CPU-only torch, non-root.
#
#   docker build -f docker/Dockerfile -t forethought .
#   docker run -p 8000:8000 -p 7447:7447 forethought
#
# Build arguments: BASE_IMAGE, any image with python3 (3.11 or later) and its venv module (default
# python:3.11-slim; scripts/image_check.py builds on a Debian bookworm base made with mmdebstrap);
# WHEELHOUSE, a folder of the build context: if it holds a torch wheel, torch and its dependencies
# are installed from it alone (--no-index), otherwise torch comes from PyTorch's CPU index (either
# way the build fails unless the installed torch is a CPU build); PIP_CERT (optional), the CA
# bundle pip trusts. Build with docker/Dockerfile.dockerignore as the ignore file (BuildKit finds
# it by name; podman: --ignorefile).
#
# The default scenarios answer as soon as /readyz is 200; their trained models are shipped in the
# package (service/forethought/server/defaults/); a missing one is trained at start-up into
# FORETHOUGHT_HOME (a volume), which the start period of the healthcheck allows for.
# tests/server/test_entrypoint.py runs the ENTRYPOINT below, exactly, and waits for readiness;
# tests/test_docker_files.py keeps this file, compose.yaml and the check scripts in step.

ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build

ARG WHEELHOUSE=docker/wheelhouse
ARG TORCH_VERSION=2.13.0
# The CA bundle pip trusts, for a build behind a TLS-inspecting proxy (a file mounted at build time).
ARG PIP_CERT

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# A venv on either base: Debian's own python3 is externally managed (PEP 668).
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin

# CPU torch first, pinned: from the wheelhouse when it has one, else from PyTorch's CPU index.
COPY ${WHEELHOUSE}/ /tmp/wheelhouse/
RUN if ls /tmp/wheelhouse/torch-*.whl >/dev/null 2>&1; then \
        pip install --no-index --find-links /tmp/wheelhouse "torch==${TORCH_VERSION}"; \
    else \
        pip install --index-url https://download.pytorch.org/whl/cpu "torch==${TORCH_VERSION}"; \
    fi \
    && python -W ignore -c "import torch, sys; sys.exit(f'not a CPU torch: CUDA {torch.version.cuda}' if torch.version.cuda else 0)"

WORKDIR /opt/forethought
COPY client/ client/
COPY pyproject.toml README.md* ./
COPY service/ service/
# torch's C++ tests and headers (for building extensions) have no use in a service: 150 MB less.
RUN pip install ./client . \
    && torch="$(python -c 'import sysconfig; print(sysconfig.get_path("purelib"))')/torch" \
    && rm -rf "$torch/test" "$torch/include" "$torch"/bin/*Test "$torch"/bin/test_*

FROM ${BASE_IMAGE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin

COPY --from=build /opt/venv /opt/venv
RUN useradd --system --uid 10001 --create-home --home-dir /home/forethought forethought \
    && mkdir -p /var/lib/forethought \
    && chown forethought:forethought /var/lib/forethought

USER forethought
WORKDIR /home/forethought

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
