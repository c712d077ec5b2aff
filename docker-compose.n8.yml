# Eight robots instead of five: the demo's file, overridden.
#
#   docker compose -f docker-compose.yml -f docker-compose.n8.yml up --build --exit-code-from collector
#
# Every process that knows the team gets --robots 8 (the certs service the
# eight ids); agents r6 to r8 are added; the router takes the config the certs
# service writes for this team (docker/zenohd.json5 names five). For another
# N, copy this file and change the 8s and the list of agents.

# YAML anchors do not cross files: the new agents' settings, as in docker-compose.yml.
x-new-agent: &new-agent
  build: {context: ., target: runtime}
  image: swarmloc:0.1.0
  volumes: ["runs:/runs"]
  restart: "no"
  depends_on:
    certs: {condition: service_completed_successfully}
    router: {condition: service_started}

x-new-agent-health: &new-agent-health
  interval: 10s
  timeout: 8s
  start_period: 30s
  retries: 3

services:
  certs:
    command: [certs, --out, /runs/security, --robot-ids, "r1,r2,r3,r4,r5,r6,r7,r8", --router, tls/router:7447,
              --allow-remote, --force]

  router:
    command: [--config, /runs/security/router.json5, --no-multicast-scouting]

  collector:
    command: [collect, --robots, "8", --out, /runs/compose, --seed, "3", --p, "0.2", --landmarks, none, --quiet,
              --force, --no-plots, --zenoh-config, /runs/security/launcher.json5]

  viewer:
    command: [viewer, --robots, "8", --save, /runs/compose/recording.rrd, --serve, --serve-ports, "9090,9877",
              --allow-remote, --landmarks, none, --report, /runs/compose/viewer.json,
              --status, /runs/compose/viewer-status.json, --zenoh-config, /runs/security/viewer.json5]

  simhub:
    command: [simhub, --robots, "8", --seed, "3", --p, "0.2", --lockstep, --landmarks, none,
              --observers, "launcher,viewer", --startup-timeout-s, "120", --report, /runs/compose/simhub.json,
              --zenoh-config, /runs/security/simhub.json5]

  agent-r1:
    command: [agent, --id, r1, --robots, "8", --seed, "3", --zenoh-config, /runs/security/r1.json5,
              --report, /runs/compose/agents/r1.json]

  agent-r2:
    command: [agent, --id, r2, --robots, "8", --seed, "3", --zenoh-config, /runs/security/r2.json5,
              --report, /runs/compose/agents/r2.json]

  agent-r3:
    command: [agent, --id, r3, --robots, "8", --seed, "3", --zenoh-config, /runs/security/r3.json5,
              --report, /runs/compose/agents/r3.json]

  agent-r4:
    command: [agent, --id, r4, --robots, "8", --seed, "3", --zenoh-config, /runs/security/r4.json5,
              --report, /runs/compose/agents/r4.json]

  agent-r5:
    command: [agent, --id, r5, --robots, "8", --seed, "3", --zenoh-config, /runs/security/r5.json5,
              --report, /runs/compose/agents/r5.json]

  agent-r6:
    <<: *new-agent
    command: [agent, --id, r6, --robots, "8", --seed, "3", --zenoh-config, /runs/security/r6.json5,
              --report, /runs/compose/agents/r6.json]
    healthcheck:
      <<: *new-agent-health
      test: [CMD, swarmloc, health, --id, r6, --zenoh-config, /runs/security/r6.json5]

  agent-r7:
    <<: *new-agent
    command: [agent, --id, r7, --robots, "8", --seed, "3", --zenoh-config, /runs/security/r7.json5,
              --report, /runs/compose/agents/r7.json]
    healthcheck:
      <<: *new-agent-health
      test: [CMD, swarmloc, health, --id, r7, --zenoh-config, /runs/security/r7.json5]

  agent-r8:
    <<: *new-agent
    command: [agent, --id, r8, --robots, "8", --seed, "3", --zenoh-config, /runs/security/r8.json5,
              --report, /runs/compose/agents/r8.json]
    healthcheck:
      <<: *new-agent-health
      test: [CMD, swarmloc, health, --id, r8, --zenoh-config, /runs/security/r8.json5]
