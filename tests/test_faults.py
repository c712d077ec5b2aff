"""Fault injection: a seeded lossy, slow, reordering link; a real-time team goes on through it."""

from __future__ import annotations

import json

import pytest

from agent.faults import REORDER_HOLD_S, FaultError, FaultSettings, FaultyLink


def test_a_link_drops_delays_and_reorders_the_chosen_fractions():
    link: FaultyLink[int] = FaultyLink(FaultSettings(loss=0.3, delay_s=0.02, reorder=0.2, seed=1))
    out: list[tuple[float, int]] = []
    for i in range(10_000):
        now = i * 0.001
        link.offer(i, now)
        out += [(now, m) for m in link.due(now)]
    in_time = list(out)
    out += [(99.0, m) for m in link.due(99.0)]  # what was still held at the end
    c = link.counters
    assert c.offered == 10_000 and c.dropped + len(out) == 10_000
    assert 0.28 < c.dropped / c.offered < 0.32 and 0.18 < c.reordered / (c.offered - c.dropped) < 0.22
    assert all(t - m * 0.001 >= 0.02 - 1e-9 for t, m in out)  # none early
    sent = [m for _, m in out]
    assert sent != sorted(sent)  # some overtaken
    late = [t - m * 0.001 for t, m in in_time]
    assert max(late) <= 0.02 + REORDER_HOLD_S + 0.001 + 1e-9


def test_the_same_seed_drops_the_same_messages():
    a: FaultyLink[int] = FaultyLink(FaultSettings(loss=0.5, seed=7))
    b: FaultyLink[int] = FaultyLink(FaultSettings(loss=0.5, seed=7))
    assert [a.offer(i, 0.0) for i in range(200)] == [b.offer(i, 0.0) for i in range(200)]


@pytest.mark.parametrize("bad", [{"loss": 1.5}, {"reorder": -0.1}, {"delay_s": -1.0}])
def test_settings_out_of_range_are_refused(bad):
    with pytest.raises(FaultError):
        FaultSettings(**bad)


def test_a_real_time_team_loses_half_its_messages_and_neither_stalls_nor_loses_an_estimate(runs, tmp_path):
    out = tmp_path / "run"
    r = runs.run(out, "--robots", "5", "--steps", "300", "--p", "0.5", "--realtime", "--inject-loss", "0.5",
                 "--inject-delay-ms", "2", "--inject-reorder", "0.1", timeout=180)
    assert r.returncode == 0, r.stderr
    agents = [json.loads((out / "agents" / f"r{i}.json").read_text()) for i in range(1, 6)]
    faults = [a["injected_faults"] for a in agents]
    assert sum(f["dropped"] for f in faults) > 0 and sum(f["reordered"] for f in faults) > 0
    assert all(a["done_step"] == 299 for a in agents)
    assert sum(a["skipped_timeout"] for a in agents) > 0  # a lost reply is skipped at its deadline, counted
    run = json.loads((out / "run.json").read_text())
    assert run["injected_faults"]["loss"] == 0.5
    assert json.loads((out / "summary.json").read_text())["failures"] == []


def test_lockstep_refuses_fault_injection(tmp_path):
    import subprocess

    from tests.conftest import SWARMLOC

    r = subprocess.run([*SWARMLOC, "swarm", "--inject-loss", "0.1", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "needs real time" in r.stderr and len(r.stderr.strip().splitlines()) == 1
