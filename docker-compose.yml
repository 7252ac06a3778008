# The moirs system as containers: a zenohd router plus one container per service and
# the simulator, all from one image (Dockerfile). Configuration is by environment:
#   MOIRS_ROBOT   robot name, the {robot} of every key expression (default arm)
#   ZENOH_CONFIG  the Zenoh client config file (connects to tcp/zenohd:7447)
#   MOIRS_SEQUENCE the simulated arm
# For hardware, drop `sim` and run actuator-bus and discovery with
# `--can-interface socketcan --can-channel can0` on a host with the CAN adapter.
x-moirs: &moirs
  image: moirs:latest
  build: .
  restart: unless-stopped
  depends_on: [zenohd]
  environment:
    MOIRS_ROBOT: ${MOIRS_ROBOT:-arm}
    ZENOH_CONFIG: /etc/moirs/zenoh-client.json5

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports: ["127.0.0.1:7447:7447"]

  sim:
    <<: *moirs
    command: ["sim", "--sequence", "${MOIRS_SEQUENCE:-H1-L3(pivot=90,port=45)-L1}"]

  discovery:
    <<: *moirs
    command: ["discovery"]

  modelgen:
    <<: *moirs
    command: ["modelgen"]

  planner:
    <<: *moirs
    command: ["planner"]

  actuator-bus:
    <<: *moirs
    command: ["actuator-bus"]

  record:
    <<: *moirs
    command: ["record", "-o", "/data/moirs.mcap"]
    volumes: ["./logs:/data"]
