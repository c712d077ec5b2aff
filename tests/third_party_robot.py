"""A robot's bridge written by a third party from docs/protocol.md alone.

It imports zenoh, msgpack and the standard library, nothing of swarmloc.
Two robots (a and b unless named) drive and see each other. For each, the bridge hands
the agent its initial belief (Prior, repeated until Ready), then publishes
its odometry (Motion) and camera frames (Frame) on its sensors key, in
stamp order, and listens to its estimates. It prints one JSON line with
what it sent and what came back.

    python third_party_robot.py --listen tcp/127.0.0.1:P --connect tcp/127.0.0.1:Q ... --team T
    python third_party_robot.py --zenoh-config team/simhub.json5 --robot-ids r1,r2   # a secure team
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time

import msgpack
import zenoh

VERSION = [1, 2]


def message(kind: str, sender: str, stamp_s: float, **fields) -> bytes:
    return msgpack.packb({"kind": kind, "v": VERSION, "sender": sender, "stamp_s": stamp_s, **fields},
                         use_bin_type=True)


def wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", help="plain TCP: the endpoint to listen on")
    ap.add_argument("--connect", action="append", default=[], help="plain TCP: an endpoint to connect to")
    ap.add_argument("--zenoh-config", help="a secure team: the config file of the role simhub (swarmloc certs)")
    ap.add_argument("--robot-ids", default="a,b", help="the two robots' ids (default: a,b)")
    ap.add_argument("--team", default="team")
    ap.add_argument("--seconds", type=float, default=8.0)
    args = ap.parse_args()

    if args.zenoh_config:
        conf = zenoh.Config.from_file(args.zenoh_config)  # its TLS files, its router, scouting off
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("peer"))
        conf.insert_json5("listen/endpoints", json.dumps([args.listen]))
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
        conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    prefix = f"swarmloc/{args.team}"
    robots = tuple(args.robot_ids.split(","))
    if len(robots) != 2:
        print(json.dumps({"error": "--robot-ids names two robots"}))
        return 1
    a, b = robots
    lock = threading.Lock()
    ready: set[str] = set()
    estimates: dict[str, list[dict]] = {r: [] for r in robots}

    def on_ready(sample) -> None:
        msg = msgpack.unpackb(sample.payload.to_bytes())
        with lock:
            ready.add(msg["sender"])

    def on_estimate(sample) -> None:
        msg = msgpack.unpackb(sample.payload.to_bytes())
        with lock:
            estimates[msg["sender"]].append(msg)

    subs = [session.declare_subscriber(f"{prefix}/robot/{r}/ready", on_ready) for r in robots]
    subs += [session.declare_subscriber(f"{prefix}/robot/{r}/estimate", on_estimate) for r in robots]
    pubs = {(r, leaf): session.declare_publisher(f"{prefix}/robot/{r}/{leaf}") for r in robots
            for leaf in ("prior", "sensors")}

    # 1. Wait for each agent's token.
    deadline = time.monotonic() + 60.0
    for r in robots:
        while not any(reply.ok is not None for reply in session.liveliness().get(f"{prefix}/alive/agent/{r}",
                                                                                   timeout=0.5)):
            if time.monotonic() > deadline:
                print(json.dumps({"error": f"agent {r} never came up"}))
                return 1
            time.sleep(0.05)

    # The true motion: a circles slowly, b drives the other way. a is well
    # localized at the start, b is not: b should gain from seeing a.
    truth = {a: [0.0, 0.0, 0.0], b: [3.0, 0.5, math.pi]}
    control = {a: (0.2, 0.1), b: (0.15, -0.05)}
    start = {a: ([0.0, 0.0, 0.0], 1e-4), b: ([3.3, 0.2, math.pi - 0.1], 0.09)}

    # 2. Priors, every 0.25 s, until each agent says Ready.
    while True:
        with lock:
            missing = [r for r in robots if r not in ready]
        if not missing:
            break
        if time.monotonic() > deadline:
            print(json.dumps({"error": f"agents {missing} never said Ready"}))
            return 1
        for r in missing:
            (x, y, yaw), var = start[r]
            cov = [var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, 0.01]
            pubs[(r, "prior")].put(message("prior", r, 0.0, step=0, x_m=x, y_m=y, yaw_rad=yaw, cov=cov))
        time.sleep(0.25)

    # 3. Odometry at 50 Hz and a camera frame at 4 Hz, each at its stamp.
    sent = {r: 0 for r in robots}
    dt = 0.02
    n = int(args.seconds / dt)
    for k in range(1, n + 1):
        t = k * dt
        for r in robots:
            v, w = control[r]
            x, y, yaw = truth[r]
            truth[r] = [x + v * dt * math.cos(yaw + 0.5 * w * dt), y + v * dt * math.sin(yaw + 0.5 * w * dt),
                        wrap(yaw + w * dt)]
        for r in robots:
            v, w = control[r]
            pubs[(r, "sensors")].put(message("motion", r, t, v_mps=v, omega_radps=w))
            sent[r] += 1
        if k % 12 == 0 or k == n:  # the last input of each robot is a frame
            for r in robots:
                other = b if r == a else a
                dx = truth[other][0] - truth[r][0]
                dy = truth[other][1] - truth[r][1]
                det = [other, math.hypot(dx, dy), wrap(math.atan2(dy, dx) - truth[r][2])]
                pubs[(r, "sensors")].put(message("frame", r, t, detections=[det]))
                sent[r] += 1
        time.sleep(dt / 10)  # ten times faster than the wall clock

    # 4. Estimates come back; wait for the one after each robot's last input.
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        with lock:
            done = all(estimates[r] and estimates[r][-1]["step"] >= sent[r] for r in robots)
        if done:
            break
        time.sleep(0.05)
    with lock:
        report = {
            "sent": sent,
            "estimates": {r: len(estimates[r]) for r in robots},
            "last_step": {r: (estimates[r][-1]["step"] if estimates[r] else -1) for r in robots},
            "last": {r: ([estimates[r][-1]["x_m"], estimates[r][-1]["y_m"]] if estimates[r] else None) for r in robots},
            "first_var_b": estimates[b][0]["cov"][0] if estimates[b] else None,
            "last_var_b": estimates[b][-1]["cov"][0] if estimates[b] else None,
            "truth": {r: truth[r][:2] for r in robots},
        }
    print(json.dumps(report))
    for s in subs:
        s.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
