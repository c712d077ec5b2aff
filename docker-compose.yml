# A 5-robot swarm demo, from `up` to a result: a Zenoh router (eclipse/zenoh),
# the simhub, one container per agent, a viewer (the live web viewer on the
# host's 127.0.0.1) and a collector that writes the run folder.
#
#   docker compose up --build --exit-code-from collector
#
# It ends by itself, with the collector's exit code: 0 when the simhub ran its
# steps and every agent's estimates came. The run folder (summary.json,
# summary.md, the CSVs, recording.rrd, every process's report) is in the
# named volume `runs`, at /runs/compose; copy it out with
#
#   docker compose cp collector:/runs/compose ./runs/compose
#
# and look at it with `swarmloc view runs/compose`. While it runs, the live
# view is at http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9877%2Fproxy
#
# Security as in every swarmloc run: the certs service first makes the team's
# CA, certificates and Zenoh config files in /runs/security (`swarmloc certs`);
# every link is mutual TLS and each process may publish only its own keys.
# Inside the compose network the router listens on all of its interfaces, as
# containers need; on the host, the router and the viewer are published on
# 127.0.0.1 only. Multicast scouting is off. More robots: docker-compose.n8.yml.
#
# The same services run without Docker, command by command, in
# tests/test_compose.py (with swarmloc's own router standing in for zenohd).
name: swarmloc

x-image: &image
  build: {context: ., target: runtime}
  image: swarmloc:0.1.0
  volumes: ["runs:/runs"]
  restart: "no"

x-member: &member
  <<: *image
  depends_on:
    certs: {condition: service_completed_successfully}
    router: {condition: service_started}

x-agent-health: &agent-health
  interval: 10s
  timeout: 8s
  start_period: 30s
  retries: 3

services:
  certs:
    <<: *image
    command: [certs, --out, /runs/security, --robot-ids, "r1,r2,r3,r4,r5", --router, tls/router:7447,
              --allow-remote, --force]

  router:
    image: eclipse/zenoh:1.10.2
    depends_on:
      certs: {condition: service_completed_successfully}
    volumes: ["runs:/runs:ro", "./docker/zenohd.json5:/etc/zenoh/zenohd.json5:ro"]
    command: [--config, /etc/zenoh/zenohd.json5, --no-multicast-scouting]
    ports: ["127.0.0.1:7447:7447"]

  collector:
    <<: *member
    command: [collect, --out, /runs/compose, --seed, "3", --p, "0.2", --landmarks, none, --quiet,
              --force, --no-plots, --zenoh-config, /runs/security/launcher.json5]

  viewer:
    <<: *member
    build: {context: ., target: viewer}
    image: swarmloc-viewer:0.1.0
    command: [viewer, --save, /runs/compose/recording.rrd, --serve, --serve-ports, "9090,9877", --allow-remote,
              --landmarks, none, --report, /runs/compose/viewer.json, --status, /runs/compose/viewer-status.json,
              --zenoh-config, /runs/security/viewer.json5]
    ports: ["127.0.0.1:9090:9090", "127.0.0.1:9877:9877"]

  simhub:
    <<: *member
    command: [simhub, --seed, "3", --p, "0.2", --lockstep, --landmarks, none, --observers, "launcher,viewer",
              --startup-timeout-s, "120", --report, /runs/compose/simhub.json,
              --zenoh-config, /runs/security/simhub.json5]

  agent-r1:
    <<: *member
    command: [agent, --id, r1, --seed, "3", --zenoh-config, /runs/security/r1.json5,
              --report, /runs/compose/agents/r1.json]
    healthcheck:
      <<: *agent-health
      test: [CMD, swarmloc, health, --id, r1, --zenoh-config, /runs/security/r1.json5]

  agent-r2:
    <<: *member
    command: [agent, --id, r2, --seed, "3", --zenoh-config, /runs/security/r2.json5,
              --report, /runs/compose/agents/r2.json]
    healthcheck:
      <<: *agent-health
      test: [CMD, swarmloc, health, --id, r2, --zenoh-config, /runs/security/r2.json5]

  agent-r3:
    <<: *member
    command: [agent, --id, r3, --seed, "3", --zenoh-config, /runs/security/r3.json5,
              --report, /runs/compose/agents/r3.json]
    healthcheck:
      <<: *agent-health
      test: [CMD, swarmloc, health, --id, r3, --zenoh-config, /runs/security/r3.json5]

  agent-r4:
    <<: *member
    command: [agent, --id, r4, --seed, "3", --zenoh-config, /runs/security/r4.json5,
              --report, /runs/compose/agents/r4.json]
    healthcheck:
      <<: *agent-health
      test: [CMD, swarmloc, health, --id, r4, --zenoh-config, /runs/security/r4.json5]

  agent-r5:
    <<: *member
    command: [agent, --id, r5, --seed, "3", --zenoh-config, /runs/security/r5.json5,
              --report, /runs/compose/agents/r5.json]
    healthcheck:
      <<: *agent-health
      test: [CMD, swarmloc, health, --id, r5, --zenoh-config, /runs/security/r5.json5]

volumes:
  # Docker makes it owned by the image's /runs (the swarm user): writable
  # whatever the host user's uid, unlike a bind mount Docker would create as root.
  runs:
