# One image for every cruciswab service; docker-compose.yml runs one container per service from it.
#   docker build -t cruciswab .
#   docker run --rm -e SERVICE=kinematics -e ZENOH_CONNECT=tls/<router-host>:7447 \
#     -v $PWD/.swab/pki/ca.pem:/app/pki/ca.pem:ro -v ... (the service's <role>.pem and .key) cruciswab
# The default command runs `python -m services.$SERVICE --config configs/$SERVICE.toml --connect $ZENOH_CONNECT
# --pki /app/pki` (mutual TLS with the service's own certificate, docs/security.md);
# docker-compose.yml spells each container's command out instead.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app

# The project and its pinned dependency ranges, from pyproject.toml (no test extras in the image).
COPY pyproject.toml README.md ./
COPY services ./services
RUN pip install . && python -c "import zenoh, rerun, msgspec, numpy, cv2"

# Default configs baked in; compose mounts ./configs over them read-only.
COPY configs ./configs

# An unprivileged user; /app/runs is where the monitor writes its recordings (a volume in compose).
RUN useradd --create-home --uid 1000 swab && mkdir -p /app/runs && chown swab:swab /app/runs
USER swab

ENV SERVICE=kinematics \
    ZENOH_CONNECT=tls/zenoh:7447
# exec: the service is PID 1's child of `init` (compose `init: true`) and gets SIGTERM directly.
CMD ["sh", "-c", "exec python -m \"services.${SERVICE}\" --config \"configs/${SERVICE}.toml\" --connect \"${ZENOH_CONNECT}\" --pki /app/pki"]
