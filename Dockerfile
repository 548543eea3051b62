# The cruciswab images; docker-compose.yml runs one container per service from them.
#   docker build --target runtime -t cruciswab:runtime .    # every service and the router
#   docker build --target monitor -t cruciswab:monitor .    # the monitor: the same plus the Rerun SDK
#   docker run --rm -e SERVICE=kinematics -e ZENOH_CONNECT=tls/<router-host>:7447 \
#     -v $PWD/.swab/pki/ca.pem:/app/pki/ca.pem:ro -v ... (the service's <role>.pem and .key) cruciswab:runtime
# The default command runs `python -m services.$SERVICE --config configs/$SERVICE.toml --connect $ZENOH_CONNECT
# --pki /app/pki` (mutual TLS with the service's own certificate, docs/security.md);
# docker-compose.yml spells each container's command out instead.
#
# Sizes, estimated from the installed distributions (their RECORD files; Docker does not run on the CI
# machines), on top of python:3.11-slim (~130 MB): the project's dependencies take ~660 MB (opencv 180,
# scipy 143, numpy 71, foxglove-sdk 56, matplotlib with its fonts and pillow ~100, zenoh 34, ...); the Rerun
# SDK adds ~700 MB (its viewer binary rerun_cli 280, rerun_bindings 210, pyarrow 176). The single image of
# before held both, ~1.5 GB, for every service; now only the monitor's does (~1.5 GB), the others ~0.8 GB.
# Multi-stage: pip, its cache and the build backend stay in the build stages, the final stages get only the
# virtual environment (python:3.11-slim has no compilers, every dependency installs from a wheel).

FROM python:3.11-slim AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/venv/bin:$PATH
WORKDIR /app

# The project's pinned dependency ranges, from pyproject.toml (no test extras in any image). The venv holds
# only the dependencies: the code runs from /app/services, as in the project folder, because its paths are
# the project root's (configs/, .swab/secrets: services/common/launch.py ROOT).
FROM base AS build
RUN python -m venv /opt/venv
COPY pyproject.toml README.md ./
COPY services ./services
RUN pip install . && pip uninstall --yes cruciswab && python -c "import zenoh, msgspec, numpy, cv2, scipy"

# The monitor's environment: the same plus the `viewer` extra (rerun-sdk).
FROM build AS build-viewer
RUN pip install ".[viewer]" && pip uninstall --yes cruciswab && python -c "import rerun"

FROM base AS service
COPY services ./services
# Default configs baked in; compose mounts ./configs over them read-only.
COPY configs ./configs
# An unprivileged user; /app/runs is where the monitor and the task runner write (a volume in compose).
RUN useradd --create-home --uid 1000 swab && mkdir -p /app/runs && chown swab:swab /app/runs
# The readiness file every service keeps fresh after announcing itself; the health check reads it
# (services/common/health.py). /tmp: writable whatever user compose runs the container as.
ENV SERVICE=kinematics \
    ZENOH_CONNECT=tls/zenoh:7447 \
    SWAB_HEALTH_FILE=/tmp/swab-ready
HEALTHCHECK --interval=3s --timeout=2s --retries=3 --start-period=60s CMD ["python", "-m", "services.common.health"]
USER swab
# exec: the service is PID 1's child of `init` (compose `init: true`) and gets SIGTERM directly.
CMD ["sh", "-c", "exec python -m \"services.${SERVICE}\" --config \"configs/${SERVICE}.toml\" --connect \"${ZENOH_CONNECT}\" --pki /app/pki"]

# Every service and the router: no Rerun SDK (no service but the monitor imports it: tests/test_compose.py).
FROM service AS runtime
COPY --from=build /opt/venv /opt/venv

FROM service AS monitor
COPY --from=build-viewer /opt/venv /opt/venv
ENV SERVICE=monitor
