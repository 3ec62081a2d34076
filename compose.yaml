# LIVE-RIS on a Raspberry Pi (on the drone) plus a ground laptop: docs/deployment.md.
#   Pi:      LIVERIS_ROUTER=<laptop address> docker compose --profile pi up -d
#   laptop:  docker compose --profile ground up -d
#   no Docker: liveris up --profile pi    (the same file, as local processes)
# Variables, all optional: LIVERIS_ROUTER, LIVERIS_ROUTER_CONFIG, LIVERIS_FC_DEVICE,
# LIVERIS_FC_BAUD, LIVERIS_RIS_DEVICE, LIVERIS_SERIAL_GID, LIVERIS_DATA, LIVERIS_UID,
# LIVERIS_GID, LIVERIS_VIEW_HOST, LIVERIS_VIEW_PORT (docs/deployment.md). There is no
# top-level `name:`: docker-compose 1.29 (Debian, Raspberry Pi OS) rejects the file
# with one; give `-p live-ris` instead.
# Any service can move: change its profile. Keys and messages: README.md.

x-liveris: &liveris
  image: live-ris:latest
  build: .
  restart: unless-stopped
  network_mode: host # zenoh scouting and low-latency loopback need the host network
  volumes:
    - ./deploy/config:/etc/liveris:ro
  stop_signal: SIGTERM
  stop_grace_period: 10s

# Healthy: the service's liveliness token is seen and it answers its status queryable
# (`liveris status --expect NAME` exits 1 otherwise). With a password_file the check
# logs in as `operator` (its password file beside the service's).
x-health: &health
  interval: 30s
  timeout: 20s
  retries: 3
  start_period: 30s

services:
  router:
    image: eclipse/zenoh:1.10.2
    # ground: beside the recorder; router: on its own, e.g. on the Pi for the secure
    # setup (deploy/zenoh/router-secure.json5), whose router must be on the critical path
    profiles: [ground, router]
    restart: unless-stopped
    network_mode: host
    command: ["--config", "/etc/zenoh/${LIVERIS_ROUTER_CONFIG:-router.json5}"]
    volumes:
      - ./deploy/zenoh:/etc/zenoh:ro

  mav-ingest:
    <<: *liveris
    profiles: [pi]
    command: ["liveris", "mav-ingest", "--config", "/etc/liveris/pi.toml",
              "--device", "/dev/liveris-fc", "--baud", "${LIVERIS_FC_BAUD:-500000}",
              "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447"]
    devices:
      - "${LIVERIS_FC_DEVICE:-/dev/ttyACM0}:/dev/liveris-fc" # UART wiring: /dev/serial0
    group_add:
      - "${LIVERIS_SERIAL_GID:-dialout}" # the group that owns the device on the host
    healthcheck:
      <<: *health
      test: ["CMD", "liveris", "status", "--config", "/etc/liveris/pi.toml",
             "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447", "--expect", "mav-ingest"]

  predictor:
    <<: *liveris
    profiles: [pi]
    command: ["liveris", "predictor", "--config", "/etc/liveris/pi.toml",
              "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "liveris", "status", "--config", "/etc/liveris/pi.toml",
             "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447", "--expect", "predictor"]

  optimizer:
    <<: *liveris
    profiles: [pi]
    command: ["liveris", "optimizer", "--config", "/etc/liveris/pi.toml",
              "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "liveris", "status", "--config", "/etc/liveris/pi.toml",
             "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447", "--expect", "optimizer"]

  ris-driver:
    <<: *liveris
    profiles: [pi]
    command: ["liveris", "ris-driver", "--config", "/etc/liveris/pi.toml",
              "--device", "/dev/liveris-ris",
              "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447"]
    devices:
      - "${LIVERIS_RIS_DEVICE:-/dev/ttyUSB0}:/dev/liveris-ris"
    group_add:
      - "${LIVERIS_SERIAL_GID:-dialout}"
    healthcheck:
      <<: *health
      test: ["CMD", "liveris", "status", "--config", "/etc/liveris/pi.toml",
             "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447", "--expect", "ris-driver"]

  recorder:
    <<: *liveris
    profiles: [ground, recorder]
    # Writes as the owner of the data folder (1000: the first user of Raspberry Pi OS
    # and of most laptops), not as the image's user, whom the folder does not know.
    user: "${LIVERIS_UID:-1000}:${LIVERIS_GID:-1000}"
    # A folder: every start, a restart after a crash too, writes a new
    # flight-<date-time>.mcap in it and never overwrites an earlier flight.
    command: ["liveris", "recorder", "--config", "/etc/liveris/ground.toml",
              "--out", "/data/",
              "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447"]
    volumes:
      - ./deploy/config:/etc/liveris:ro
      - "${LIVERIS_DATA:-./runs}:/data"
    healthcheck:
      <<: *health
      test: ["CMD", "liveris", "status", "--config", "/etc/liveris/ground.toml",
             "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447", "--expect", "recorder"]

  view:
    <<: *liveris
    # An image of its own, with foxglove-sdk: the services' image, the Pi's, has no
    # viewer (the Dockerfile's EXTRAS; docs/deployment.md).
    image: live-ris-view:latest
    build:
      context: .
      args:
        EXTRAS: view
    profiles: [ground, view]
    # Foxglove's WebSocket on the laptop (README, "Watching a flight in Foxglove"). On
    # loopback unless LIVERIS_VIEW_HOST says otherwise: whoever reaches the port sees
    # the whole bus.
    command: ["liveris", "view", "--config", "/etc/liveris/ground.toml",
              "--host", "${LIVERIS_VIEW_HOST:-127.0.0.1}", "--port", "${LIVERIS_VIEW_PORT:-8765}",
              "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "liveris", "status", "--config", "/etc/liveris/ground.toml",
             "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447", "--expect", "view"]
