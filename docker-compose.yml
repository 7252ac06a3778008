# The moirs system as containers: a zenohd router plus one container per service and
# the simulator, all from one image (Dockerfile). Secure by default (docs/security.md):
# the one-shot `certs` container makes a CA and one certificate per role in ./certs the
# first time (`moirs certs ... --exist-ok` keeps them afterwards); zenohd runs mTLS only
# with the shipped ACL (deploy/zenohd-secure.json5, generated from common/fabric/acl.py);
# every service connects with its own role's certificate (ZENOH_CONFIG=.../ROLE.json5).
# Configuration is by environment:
#   MOIRS_ROBOT    robot name, the {robot} of every key expression (default arm)
#   MOIRS_SEQUENCE the simulated arm
# For hardware, drop `sim` and run actuator-bus and discovery with
# `--can-interface socketcan --can-channel can0` on a host with the CAN adapter.
# The recorder writes ./logs/moirs.mcap; after a restart it continues in moirs.1.mcap,
# moirs.2.mcap ... (never overwriting) and logs every part of the recording so far.
x-moirs: &moirs
  image: moirs:latest
  build: .
  restart: unless-stopped
  depends_on:
    certs: { condition: service_completed_successfully }
    zenohd: { condition: service_started }
  volumes: ["./certs:/etc/moirs/certs:ro"]

x-robot: &robot
  MOIRS_ROBOT: ${MOIRS_ROBOT:-arm}

services:
  certs:
    image: moirs:latest
    build: .
    restart: "no"
    command: ["certs", "/etc/moirs/certs", "--connect", "tls/zenohd:7447", "--exist-ok"]
    volumes: ["./certs:/etc/moirs/certs"]

  zenohd:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    depends_on:
      certs: { condition: service_completed_successfully }
    command: ["--config", "/etc/moirs/zenohd-secure.json5"]
    volumes:
      - "./deploy/zenohd-secure.json5:/etc/moirs/zenohd-secure.json5:ro"
      - "./certs:/etc/moirs/certs:ro"
    ports: ["127.0.0.1:7447:7447"]

  sim:
    <<: *moirs
    environment: { <<: *robot, ZENOH_CONFIG: /etc/moirs/certs/sim.json5 }
    command: ["sim", "--sequence", "${MOIRS_SEQUENCE:-H1-L3(pivot=90,port=45)-L1}"]

  discovery:
    <<: *moirs
    environment: { <<: *robot, ZENOH_CONFIG: /etc/moirs/certs/discovery.json5 }
    command: ["discovery"]

  modelgen:
    <<: *moirs
    environment: { <<: *robot, ZENOH_CONFIG: /etc/moirs/certs/modelgen.json5 }
    command: ["modelgen"]

  planner:
    <<: *moirs
    environment: { <<: *robot, ZENOH_CONFIG: /etc/moirs/certs/planner.json5 }
    command: ["planner"]

  actuator-bus:
    <<: *moirs
    environment: { <<: *robot, ZENOH_CONFIG: /etc/moirs/certs/actuator-bus.json5 }
    command: ["actuator-bus"]

  record:
    <<: *moirs
    environment: { <<: *robot, ZENOH_CONFIG: /etc/moirs/certs/recorder.json5 }
    command: ["record", "-o", "/data/moirs.mcap"]
    volumes: ["./certs:/etc/moirs/certs:ro", "./logs:/data"]
