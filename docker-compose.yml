# cruciswab across containers (and machines): one Zenoh router plus one container per service, all built
# from ./Dockerfile, configs mounted read-only. Simulated world: `docker compose --profile sim up`.
#
#   docker compose --profile sim up --build     # the whole simulated stack on this host
#   docker compose up kinematics motors         # only some services (the router comes with them)
#
# Every service connects as a client to the router service `zenoh` (tcp/zenoh:7447). Across machines, run
# this file on each host with the services that belong there (e.g. motors and vision on the robot's
# computer, task and monitor on the operator's) and list the other hosts' routers under connect/endpoints
# in configs/zenoh/compose-router.json5: the routers connect to each other, the services only to their own.
# A service that stops is not restarted: a dead service cannot be trusted to come back in a safe state.
name: cruciswab

x-service: &service
  build:
    context: .
    dockerfile: Dockerfile
  image: cruciswab:latest
  init: true
  restart: "no"
  stop_grace_period: 15s
  depends_on:
    - zenoh
  volumes:
    - ./configs:/app/configs:ro

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    init: true
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/compose-router.json5"]
    volumes:
      - ./configs/zenoh/compose-router.json5:/etc/zenoh/compose-router.json5:ro
    ports:
      # Other hosts' routers connect here (see the header). Use "127.0.0.1:7447:7447" on a single host.
      - "7447:7447"

  kinematics:
    <<: *service
    environment:
      SERVICE: kinematics
    command: ["python", "-m", "services.kinematics", "--config", "configs/kinematics.toml",
              "--connect", "tcp/zenoh:7447"]

  motors:
    <<: *service
    environment:
      SERVICE: motors
    command: ["python", "-m", "services.motors", "--config", "configs/motors.toml",
              "--connect", "tcp/zenoh:7447"]
    # Real drives: a config with the serial backend (configs/real/motors.toml) and the port, e.g.
    # devices: ["/dev/ttyUSB0:/dev/ttyUSB0"]

  platform:
    <<: *service
    environment:
      SERVICE: platform
    command: ["python", "-m", "services.platform", "--config", "configs/platform.toml",
              "--connect", "tcp/zenoh:7447"]
    # Real stage: configs/real/platform.toml (serial backend) and its port, e.g.
    # devices: ["/dev/ttyUSB2:/dev/ttyUSB2"]

  vision:
    <<: *service
    environment:
      SERVICE: vision
    command: ["python", "-m", "services.vision", "--config", "configs/vision.toml",
              "--connect", "tcp/zenoh:7447"]
    # Real tool head: devices: ["/dev/video0:/dev/video0", "/dev/ttyUSB1:/dev/ttyUSB1"]

  task:
    <<: *service
    environment:
      SERVICE: task
    command: ["python", "-m", "services.task", "--config", "configs/task.toml",
              "--connect", "tcp/zenoh:7447"]

  monitor:
    <<: *service
    environment:
      SERVICE: monitor
    # Records to ./runs/monitor/compose.rrd and serves it; inside the container the servers bind all
    # interfaces, and the ports below publish them on the host's loopback only. Watch from this host:
    #   rerun rerun+http://127.0.0.1:9876/proxy    or    http://127.0.0.1:9090/?url=rerun+http://127.0.0.1:9876/proxy
    command: ["python", "-m", "services.monitor", "--config", "configs/monitor.toml",
              "--connect", "tcp/zenoh:7447", "--save", "runs/monitor/compose.rrd",
              "--serve", "--bind", "0.0.0.0", "--grpc-port", "9876", "--web-port", "9090"]
    # Create ./runs first (mkdir -p runs) so it belongs to you; files are written as this user.
    user: "${SWAB_UID:-1000}:${SWAB_GID:-1000}"
    volumes:
      - ./configs:/app/configs:ro
      - ./runs:/app/runs
    ports:
      - "127.0.0.1:9876:9876"
      - "127.0.0.1:9090:9090"

  sim:
    <<: *service
    profiles: [sim]
    environment:
      SERVICE: sim
    command: ["python", "-m", "services.sim", "--config", "configs/sim.toml",
              "--connect", "tcp/zenoh:7447"]
