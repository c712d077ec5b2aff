# A 5-robot swarm demo: a Zenoh router, the simhub and one container per agent.
#
#   docker compose up --build        (then look at runs/compose/)
#
# The same topology runs without Docker as `swarmloc swarm --router`, which
# the integration tests exercise with real processes. Inside the compose
# network the router listens on all of its interfaces, as containers need;
# on the host it is published on 127.0.0.1 only. Multicast scouting is off.
name: swarmloc

x-swarmloc: &swarmloc
  build: .
  image: swarmloc:0.1.0
  depends_on: [router]
  volumes: ["./runs:/runs"]
  environment:
    CI: "true"
  restart: "no"

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: [--listen, tcp/0.0.0.0:7447, --no-multicast-scouting]
    ports: ["127.0.0.1:7447:7447"]

  simhub:
    <<: *swarmloc
    command: [simhub, --seed, "3", --p, "0.2", --lockstep, --landmarks, none, --startup-timeout-s, "120",
              --mode, client, --connect, tcp/router:7447, --report, /runs/compose/simhub.json]

  agent-r1:
    <<: *swarmloc
    command: [agent, --id, r1, --seed, "3", --mode, client, --connect, tcp/router:7447,
              --report, /runs/compose/agents/r1.json]

  agent-r2:
    <<: *swarmloc
    command: [agent, --id, r2, --seed, "3", --mode, client, --connect, tcp/router:7447,
              --report, /runs/compose/agents/r2.json]

  agent-r3:
    <<: *swarmloc
    command: [agent, --id, r3, --seed, "3", --mode, client, --connect, tcp/router:7447,
              --report, /runs/compose/agents/r3.json]

  agent-r4:
    <<: *swarmloc
    command: [agent, --id, r4, --seed, "3", --mode, client, --connect, tcp/router:7447,
              --report, /runs/compose/agents/r4.json]

  agent-r5:
    <<: *swarmloc
    command: [agent, --id, r5, --seed, "3", --mode, client, --connect, tcp/router:7447,
              --report, /runs/compose/agents/r5.json]
