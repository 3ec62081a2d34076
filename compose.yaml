# LIVE-RIS on a Raspberry Pi (on the drone) plus a ground laptop.
#   Pi:      docker compose --profile pi up -d        (LIVERIS_ROUTER=<laptop address>)
#   laptop:  docker compose --profile ground up -d
#   no Docker: liveris up --profile pi    (the same file, as local processes)
# Any service can move: change its profile. Keys and messages: README.md.
name: live-ris

x-liveris: &liveris
  image: live-ris:latest
  build: .
  restart: unless-stopped
  network_mode: host # zenoh scouting and low-latency loopback need the host network
  volumes:
    - ./deploy/config:/etc/liveris:ro
  stop_signal: SIGTERM
  stop_grace_period: 10s

services:
  router:
    image: eclipse/zenoh:1.10.2
    profiles: [ground]
    restart: unless-stopped
    network_mode: host
    command: ["--config", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh:/etc/zenoh:ro

  mav-ingest:
    <<: *liveris
    profiles: [pi]
    command: ["liveris", "mav-ingest", "--config", "/etc/liveris/pi.toml",
              "--device", "/dev/ttyACM0", "--baud", "500000",
              "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447"]
    devices:
      - /dev/ttyACM0:/dev/ttyACM0

  predictor:
    <<: *liveris
    profiles: [pi]
    command: ["liveris", "predictor", "--config", "/etc/liveris/pi.toml",
              "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447"]

  optimizer:
    <<: *liveris
    profiles: [pi]
    command: ["liveris", "optimizer", "--config", "/etc/liveris/pi.toml",
              "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447"]

  ris-driver:
    <<: *liveris
    profiles: [pi]
    command: ["liveris", "ris-driver", "--config", "/etc/liveris/pi.toml",
              "--device", "/dev/ttyUSB0",
              "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447"]
    devices:
      - /dev/ttyUSB0:/dev/ttyUSB0

  recorder:
    <<: *liveris
    profiles: [ground]
    command: ["liveris", "recorder", "--config", "/etc/liveris/ground.toml",
              "--out", "/data/flight.mcap",
              "--connect", "tcp/${LIVERIS_ROUTER:-127.0.0.1}:7447"]
    volumes:
      - ./deploy/config:/etc/liveris:ro
      - ./runs:/data
