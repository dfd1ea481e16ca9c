# syntax=docker/dockerfile:1
#
# The CRAM Teleop image. One image, two programs:
#
#   cram-teleop serve ...      the controller process, the viser scene and the HTTP API (default)
#   cram-teleop drive-sim ...  the simulated drive
#
# Build from the repository root (the context is filtered by /.dockerignore):
#
#   docker build -f docker/Dockerfile -t cram-teleop:local .
#
# or let docker/compose.yaml build it. Inside a container `serve` must bind 0.0.0.0, which
# it only does with an explicit token (CRAM_TOKEN); publish its ports on 127.0.0.1 only.
# The health check asks the API's /api/v1/health on CRAM_API_PORT (default 8000); services
# that run drive-sim replace it (see docker/compose.yaml).

FROM python:3.11-slim

# uid of the user the programs run as. Make it yours (`id -u`) so that the private keys made
# by docker/zenoh/make-certs.sh (mode 600) are readable when mounted into the container.
ARG UID=1000

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OMP_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1 \
    NUMBA_CACHE_DIR=/opt/numba-cache

RUN useradd --uid "${UID}" --user-group --create-home --shell /usr/sbin/nologin cram \
    && install -d -o cram -g cram -m 0750 /data

WORKDIR /opt/cram-teleop
COPY . .
# A regular (not editable) install into the image's Python; the sources are then removed,
# the robot description and web assets live on inside the installed package.
# The IK and collision kernels are compiled here, once, into NUMBA_CACHE_DIR (owned by the runtime user:
# numba uses a cache directory only where it may write), so containers start without a compile.
RUN pip install . \
    && cd / && rm -rf /opt/cram-teleop \
    && python -c "import cram_teleop.core._kernels, cram_teleop.core._broad_phase, cram_teleop.core._rows, cram_teleop.core._tick" \
    && chown -R cram:cram /opt/numba-cache \
    && cram-teleop --help >/dev/null

USER cram
WORKDIR /data
EXPOSE 8000 8080

HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/api/v1/health' % os.environ.get('CRAM_API_PORT', '8000'), timeout=3)" || exit 1

ENTRYPOINT ["cram-teleop"]
CMD ["serve", "--host", "0.0.0.0"]
