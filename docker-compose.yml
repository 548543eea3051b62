# cruciswab across containers (and machines): one Zenoh router plus one container per service, built from
# ./Dockerfile (target `runtime`; the monitor's, `monitor`, adds the Rerun SDK), configs mounted read-only.
# Secure by default (docs/security.md): every link is mutual TLS and the router enforces the access control
# generated from the topic registry, deny by default.
#
#   swab certs init .swab/pki --host zenoh          # once: the CA and one certificate per role (SAN "zenoh")
#   mkdir -p runs                                    # the ledger and the recordings, owned by you
#   SWAB_PROFILE=sim docker compose --profile sim up --build    # the whole simulated stack on this host
#   SWAB_PROFILE=sim docker compose --profile sim up --build --wait   # the same, detached, once all are healthy
#   docker compose up kinematics motors              # only some services (the router comes with them)
#
# Starts in any order: the router is healthy once its TLS port listens; a service once it has announced
# itself and is still on the bus (`python -m services.common.health`: a readiness file the service refreshes
# every 2 s while its session reaches the router, services/common/health.py says why not a Zenoh query).
# Every service waits for a healthy router (depends_on), the task runner also for the devices it drives; and
# a service started before its router anyway (another host, `--no-deps`) retries for 30 s
# (configs/zenoh/client.json5), then exits 1 and is started again (`restart: on-failure`). A restart is safe:
# every actuator starts disabled and never moves on its own, and the runner stays in `fault` until the
# operator re-arms (docs/safety.md). A service stopped on purpose (exit 0) stays stopped.
#
# The router is the project's own (`python -m services.stack.router`, the same as `swab up`'s): it generates
# the access control for SWAB_PROFILE (`real` by default: nothing may use sim/**) and logs every denied
# attempt. Every service connects to it as a client at tls/zenoh:7447 with its own certificate, mounted
# read-only: a container holds only its own key. The containers run as SWAB_UID:SWAB_GID (default 1000) so
# they can read the 0600 keys `swab certs init` wrote as that user.
#
# Across machines: run this file on each host with the services that belong there; the routers connect to
# each other over TLS (each presents the `router` certificate, whose SANs must name every router host:
# `swab certs init --host zenoh --host robot-host.local`), e.g. add `--connect tls/robot-host.local:7447` to
# the router's command. SWAB_ROUTER_BIND=0.0.0.0 publishes the TLS port beyond this host's loopback; no plain
# TCP port exists.
name: cruciswab

x-service: &service
  build:
    context: .
    dockerfile: Dockerfile
    target: runtime
  image: cruciswab:runtime
  init: true
  restart: on-failure
  stop_grace_period: 25s
  user: "${SWAB_UID:-1000}:${SWAB_GID:-1000}"
  healthcheck: &health
    # The readiness file named by SWAB_HEALTH_FILE (the Dockerfile sets it): written after announce(), no older
    # than 6 s, by the process that still runs. Exit 0 healthy, 1 unhealthy, the reason in `docker inspect`.
    test: ["CMD", "python", "-m", "services.common.health"]
    # Every 3 s (a fresh interpreter, standard library only: ~50 ms); no `start_interval`, which compose
    # before 2.20 refuses, so a dependent starts at most ~3 s after its dependency is ready.
    interval: 3s
    timeout: 2s
    retries: 3
    # Imports and a first connection on a slow host: failures meanwhile do not count.
    start_period: 60s
  depends_on:
    zenoh:
      condition: service_healthy

services:
  zenoh:
    <<: *service
    restart: unless-stopped
    depends_on: {}
    healthcheck:
      <<: *health
      # Its TLS port is listening (/proc/net/tcp): not a connect, which the router's audit would log as a
      # refused TLS handshake every 3 s.
      test: ["CMD", "python", "-m", "services.common.health", "--listening", "7447"]
    environment:
      SERVICE: router
    command: ["python", "-m", "services.stack.router", "--config", "configs/zenoh/compose-router.json5",
              "--listen", "tls/0.0.0.0:7447", "--pki", "/app/pki", "--prefix", "swab",
              "--profile", "${SWAB_PROFILE:-real}"]
    volumes:
      - ./configs:/app/configs:ro
      - ./.swab/pki/ca.pem:/app/pki/ca.pem:ro
      - ./.swab/pki/router.pem:/app/pki/router.pem:ro
      - ./.swab/pki/router.key:/app/pki/router.key:ro
    ports:
      # Only the TLS port; on this host's loopback unless SWAB_ROUTER_BIND says otherwise (other hosts' routers).
      - "${SWAB_ROUTER_BIND:-127.0.0.1}:7447:7447"

  kinematics:
    <<: *service
    environment:
      SERVICE: kinematics
    command: ["python", "-m", "services.kinematics", "--config", "configs/kinematics.toml",
              "--connect", "tls/zenoh:7447", "--pki", "/app/pki"]
    volumes:
      - ./configs:/app/configs:ro
      - ./.swab/pki/ca.pem:/app/pki/ca.pem:ro
      - ./.swab/pki/kinematics.pem:/app/pki/kinematics.pem:ro
      - ./.swab/pki/kinematics.key:/app/pki/kinematics.key:ro

  motors:
    <<: *service
    environment:
      SERVICE: motors
    command: ["python", "-m", "services.motors", "--config", "configs/motors.toml",
              "--connect", "tls/zenoh:7447", "--pki", "/app/pki"]
    volumes:
      - ./configs:/app/configs:ro
      - ./.swab/pki/ca.pem:/app/pki/ca.pem:ro
      - ./.swab/pki/motors.pem:/app/pki/motors.pem:ro
      - ./.swab/pki/motors.key:/app/pki/motors.key:ro
    # Real drives: a config with the serial backend (configs/real/motors.toml) and the port, e.g.
    # devices: ["/dev/ttyUSB0:/dev/ttyUSB0"]

  platform:
    <<: *service
    environment:
      SERVICE: platform
    command: ["python", "-m", "services.platform", "--config", "configs/platform.toml",
              "--connect", "tls/zenoh:7447", "--pki", "/app/pki"]
    volumes:
      - ./configs:/app/configs:ro
      - ./.swab/pki/ca.pem:/app/pki/ca.pem:ro
      - ./.swab/pki/platform.pem:/app/pki/platform.pem:ro
      - ./.swab/pki/platform.key:/app/pki/platform.key:ro
    # Real stage: configs/real/platform.toml (serial backend) and its port, e.g.
    # devices: ["/dev/ttyUSB2:/dev/ttyUSB2"]

  vision:
    <<: *service
    environment:
      SERVICE: vision
    command: ["python", "-m", "services.vision", "--config", "configs/vision.toml",
              "--connect", "tls/zenoh:7447", "--pki", "/app/pki"]
    volumes:
      - ./configs:/app/configs:ro
      - ./.swab/pki/ca.pem:/app/pki/ca.pem:ro
      - ./.swab/pki/vision.pem:/app/pki/vision.pem:ro
      - ./.swab/pki/vision.key:/app/pki/vision.key:ro
    # Real tool head: devices: ["/dev/video0:/dev/video0", "/dev/ttyUSB1:/dev/ttyUSB1"]

  task:
    <<: *service
    environment:
      SERVICE: task
    # The runner comes up once the devices it drives are ready: healthy `task` means the stack can run.
    # Not on the simulator: it exists only in the sim profile.
    depends_on:
      zenoh:
        condition: service_healthy
      kinematics:
        condition: service_healthy
      motors:
        condition: service_healthy
      platform:
        condition: service_healthy
      vision:
        condition: service_healthy
    # The ledger (runs/ledger.sqlite) and the patient-pseudonym key (.swab/secrets): only this container.
    command: ["python", "-m", "services.task", "--config", "configs/task.toml",
              "--connect", "tls/zenoh:7447", "--pki", "/app/pki"]
    volumes:
      - ./configs:/app/configs:ro
      - ./.swab/pki/ca.pem:/app/pki/ca.pem:ro
      - ./.swab/pki/task.pem:/app/pki/task.pem:ro
      - ./.swab/pki/task.key:/app/pki/task.key:ro
      - ./runs:/app/runs
      - ./.swab/secrets:/app/.swab/secrets

  monitor:
    <<: *service
    # The only image with the Rerun SDK and its viewer (~0.7 GB of the old 1.4 GB image: Dockerfile).
    build:
      context: .
      dockerfile: Dockerfile
      target: monitor
    image: cruciswab:monitor
    environment:
      SERVICE: monitor
    # Records to ./runs/monitor/compose.rrd and serves it; inside the container the servers bind all
    # interfaces, and the ports below publish them on the host's loopback only. Watch from this host:
    #   rerun rerun+http://127.0.0.1:9877/proxy    or    http://127.0.0.1:9090/?url=rerun+http://127.0.0.1:9877/proxy
    # (9877, as configs/monitor.toml: a viewer keeps Rerun's usual 9876 for itself.)
    command: ["python", "-m", "services.monitor", "--config", "configs/monitor.toml",
              "--connect", "tls/zenoh:7447", "--pki", "/app/pki",
              "--save", "runs/monitor/compose.rrd", "--serve", "--bind", "0.0.0.0", "--grpc-port", "9877",
              "--web-port", "9090"]
    volumes:
      - ./configs:/app/configs:ro
      - ./.swab/pki/ca.pem:/app/pki/ca.pem:ro
      - ./.swab/pki/monitor.pem:/app/pki/monitor.pem:ro
      - ./.swab/pki/monitor.key:/app/pki/monitor.key:ro
      - ./runs:/app/runs
    ports:
      - "127.0.0.1:9877:9877"
      - "127.0.0.1:9090:9090"

  sim:
    <<: *service
    profiles: [sim]
    environment:
      SERVICE: sim
    command: ["python", "-m", "services.sim", "--config", "configs/sim.toml",
              "--connect", "tls/zenoh:7447", "--pki", "/app/pki"]
    volumes:
      - ./configs:/app/configs:ro
      - ./.swab/pki/ca.pem:/app/pki/ca.pem:ro
      - ./.swab/pki/sim.pem:/app/pki/sim.pem:ro
      - ./.swab/pki/sim.key:/app/pki/sim.key:ro
