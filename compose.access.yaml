# Access control on the compose cell (pickassist.bus.access), merged over compose.yaml:
#
#   pickassist access credentials secrets      # a password per role, in ./secrets (private)
#   docker compose -f compose.yaml -f compose.access.yaml up
#
# The router runs config/compose-router-access.json5 (made by `pickassist access
# compose-config` from compose-router.json5): it admits only the users of the dictionary
# in the secret router_dictionary and lets each role put and receive only its own keys.
# Each service container authenticates as its role with the credentials mounted as the
# secret named after it (PICKASSIST_ZENOH_CREDENTIALS).  The tools on the host connect as
# the observer (topics, echo, hz) or replay role:
#   PICKASSIST_ZENOH_CREDENTIALS=secrets/observer.credentials pickassist topics
# tests/test_compose.py checks that every service is here with its own role.
version: "3.8"

services:
  zenoh:
    command: ["-c", "/config/compose-router-access.json5"]
    secrets:
      - router_dictionary

  world:
    environment:
      PICKASSIST_ZENOH_CREDENTIALS: "/run/secrets/world"
    secrets:
      - world

  tracker:
    environment:
      PICKASSIST_ZENOH_CREDENTIALS: "/run/secrets/tracker"
    secrets:
      - tracker

  obstacle:
    environment:
      PICKASSIST_ZENOH_CREDENTIALS: "/run/secrets/obstacle"
    secrets:
      - obstacle

  grasp:
    environment:
      PICKASSIST_ZENOH_CREDENTIALS: "/run/secrets/grasp"
    secrets:
      - grasp

  predictor:
    environment:
      PICKASSIST_ZENOH_CREDENTIALS: "/run/secrets/predictor"
    secrets:
      - predictor

  executor:
    environment:
      PICKASSIST_ZENOH_CREDENTIALS: "/run/secrets/executor"
    secrets:
      - executor

  recorder:
    environment:
      PICKASSIST_ZENOH_CREDENTIALS: "/run/secrets/recorder"
    secrets:
      - recorder

# the files `pickassist access credentials secrets` writes (not in the repository, nor the image)
secrets:
  world:
    file: ./secrets/world.credentials
  tracker:
    file: ./secrets/tracker.credentials
  obstacle:
    file: ./secrets/obstacle.credentials
  grasp:
    file: ./secrets/grasp.credentials
  predictor:
    file: ./secrets/predictor.credentials
  executor:
    file: ./secrets/executor.credentials
  recorder:
    file: ./secrets/recorder.credentials
  router_dictionary:
    file: ./secrets/router.dictionary
