# PickAssist on a cell: the eclipse/zenoh router and one container per service.
# Each service runs the same command as `pickassist up` starts (tests/test_compose.py
# checks it); inside compose the bus options come from config/compose.json5
# (PICKASSIST_ZENOH_CONFIG=compose in the image). The router's port is published on the
# host's 127.0.0.1 only. Multicast scouting is off in every configuration.
# CPU shares mirror the launcher's niceness (pickassist/cell.py CELL_NICENESS; CFS weight
# 1024 / 1.25^nice): the hand -> plan path (tracker, predictor, executor) goes first.
# The predictor also runs its threads at SCHED_FIFO (pickassist/cell.py CELL_REALTIME,
# pickassist/realtime.py), hence SYS_NICE; where the engine gives containers no real-time
# budget (cgroup v1 without --cpu-rt-runtime) a service says so once and runs fair-scheduled.
# `version` is obsolete for Compose v2 (it ignores it) but lets Debian's docker-compose 1.29 check the file.
version: "3.8"

services:
  zenoh:
    image: eclipse/zenoh:1.5.0
    command: ["-c", "/config/compose-router.json5"]
    volumes:
      - "./config:/config:ro"
    ports:
      - "127.0.0.1:7447:7447"
    restart: unless-stopped

  world:
    build: .
    image: pickassist:latest
    cpu_shares: 336
    command: ["python", "-m", "services.world", "--scenario", "scenarios/ocwc_env5.json"]
    depends_on:
      - zenoh
    restart: unless-stopped

  tracker:
    build: .
    image: pickassist:latest
    command: ["python", "-m", "services.tracker"]
    depends_on:
      - zenoh
    restart: unless-stopped

  obstacle:
    build: .
    image: pickassist:latest
    cpu_shares: 110
    command: ["python", "-m", "services.obstacle"]
    depends_on:
      - zenoh
    restart: unless-stopped

  grasp:
    build: .
    image: pickassist:latest
    cpu_shares: 336
    command: ["python", "-m", "services.grasp"]
    depends_on:
      - zenoh
    restart: unless-stopped

  predictor:
    build: .
    image: pickassist:latest
    command: ["python", "-m", "services.predictor", "--model", "out/model.msgpack"]
    environment:
      PICKASSIST_REALTIME_PRIORITY: "20"
    cap_add:
      - SYS_NICE
    depends_on:
      - zenoh
    restart: unless-stopped

  executor:
    build: .
    image: pickassist:latest
    command: ["python", "-m", "services.executor", "--prepare", "cloth"]
    depends_on:
      - zenoh
    restart: unless-stopped

  recorder:
    build: .
    image: pickassist:latest
    cpu_shares: 336
    command: ["python", "-m", "services.recorder", "--dir", "/app/runs", "--seed", "cell=0", "--meta", "scenario=scenarios/ocwc_env5.json", "--meta", "model=out/model.msgpack"]
    depends_on:
      - zenoh
    restart: unless-stopped
    volumes:
      - "runs:/app/runs"

volumes:
  runs: {}
