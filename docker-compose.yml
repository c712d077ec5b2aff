# A 5-robot swarm demo: a Zenoh router, the simhub and one container per agent.
#
#   docker compose up --build        (then look at runs/compose/)
#
# The same topology runs without Docker as `swarmloc swarm --router`, which
# the integration tests exercise with real processes. The `certs` service
# first makes the team's CA, certificates and Zenoh config files in
# runs/compose/security (`swarmloc certs`): every link is then mutual TLS, and
# each process may publish only its own keys. Inside the compose network the
# router listens on all of its interfaces, as containers need; on the host it
# is published on 127.0.0.1 only. Multicast scouting is off.
name: swarmloc

x-swarmloc: &swarmloc
  build: .
  image: swarmloc:0.1.0
  depends_on:
    certs: {condition: service_completed_successfully}
    router: {condition: service_started}
  volumes: ["./runs:/runs"]
  environment:
    CI: "true"
  restart: "no"

services:
  certs:
    build: .
    image: swarmloc:0.1.0
    volumes: ["./runs:/runs"]
    command: [certs, --out, /runs/compose/security, --robot-ids, "r1,r2,r3,r4,r5", --router, tls/router:7447,
              --allow-remote, --force]
    restart: "no"

  router:
    image: eclipse/zenoh:1.10.2
    depends_on:
      certs: {condition: service_completed_successfully}
    volumes: ["./runs:/runs"]
    command: [--config, /runs/compose/security/router.json5, --no-multicast-scouting]
    ports: ["127.0.0.1:7447:7447"]

  simhub:
    <<: *swarmloc
    command: [simhub, --seed, "3", --p, "0.2", --lockstep, --landmarks, none, --startup-timeout-s, "120",
              --zenoh-config, /runs/compose/security/simhub.json5, --report, /runs/compose/simhub.json]

  agent-r1:
    <<: *swarmloc
    command: [agent, --id, r1, --seed, "3", --zenoh-config, /runs/compose/security/r1.json5,
              --report, /runs/compose/agents/r1.json]

  agent-r2:
    <<: *swarmloc
    command: [agent, --id, r2, --seed, "3", --zenoh-config, /runs/compose/security/r2.json5,
              --report, /runs/compose/agents/r2.json]

  agent-r3:
    <<: *swarmloc
    command: [agent, --id, r3, --seed, "3", --zenoh-config, /runs/compose/security/r3.json5,
              --report, /runs/compose/agents/r3.json]

  agent-r4:
    <<: *swarmloc
    command: [agent, --id, r4, --seed, "3", --zenoh-config, /runs/compose/security/r4.json5,
              --report, /runs/compose/agents/r4.json]

  agent-r5:
    <<: *swarmloc
    command: [agent, --id, r5, --seed, "3", --zenoh-config, /runs/compose/security/r5.json5,
              --report, /runs/compose/agents/r5.json]
