"""The real command line, run as a user runs it."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from simhub.config import ScenarioConfig
from swarmloc.eval.evaluate import run_seed
from swarmloc.eval.catalog import METHODS
from swarmloc.eval.methods import STATE_COLUMNS

SUMMARY_KEYS = ("pos_mean_err_m", "pos_rmse_m", "yaw_rmse_rad", "anees", "n_fused", "n_gated")


def swarmloc(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("swarmloc")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "swarmloc.cli"]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run(cmd + list(args), capture_output=True, text=True, timeout=timeout, env=env)


def test_help_lists_subcommands_and_units():
    top = swarmloc("--help")
    assert top.returncode == 0 and "sim" in top.stdout
    sim = swarmloc("sim", "--help")
    assert sim.returncode == 0
    for text in ("--seeds", "--sweep-p", "--dt-s", "[s]", "[m/s]", "[rad/s]", "--period-steps", "--fov-deg"):
        assert text in sim.stdout


def test_no_subcommand_prints_help_and_fails():
    r = swarmloc()
    assert r.returncode == 1 and "sim" in r.stdout


def test_acceptance_invocation_all_methods(tmp_path):
    out = tmp_path / "run"
    r = swarmloc("sim", "--scenario", "paper", "--seeds", "0:10", "--p", "0.2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    methods = ("dr", "l-ekf", "de-ekf", "c-ekf")  # 'all': the references and the paper's rule
    assert tuple(summary["methods"]) == methods
    for m in methods:
        s = summary["methods"][m]
        assert all(np.isfinite(s[k]) for k in SUMMARY_KEYS)
        assert set(s["per_seed"]) == {str(i) for i in range(10)}
        assert s["pos_mean_err_m"] == pytest.approx(np.mean([v["pos_mean_err_m"] for v in s["per_seed"].values()]))
    errs = {m: summary["methods"][m]["pos_mean_err_m"] for m in methods}
    assert errs["dr"] == max(errs.values())
    for name in ("config.json", "summary.md", "truth.csv", "plots/trajectory.png", "plots/errors_over_time.png", "plots/nees_over_time.png"):
        assert (out / name).stat().st_size > 0, name
    for m in methods:
        with (out / "estimates" / f"{m}.csv").open() as f:
            header = next(csv.reader(f))
        assert header[:4] == ["seed", "step", "stamp_s", "robot"]
        assert tuple(header[4:]) == STATE_COLUMNS
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["p"] == 0.2 and config["seeds"] == list(range(10))
    assert "DE-EKF" in r.stdout and "run folder" in r.stdout


def test_acceptance_invocation_one_method_and_csv_matches_the_library(tmp_path):
    out = tmp_path / "run"
    r = swarmloc("sim", "--scenario", "paper", "--seeds", "3", "--p", "0.5", "--methods", "de-ekf", "--out", str(out))
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["methods"]) == ["de-ekf"]
    rows = list(csv.DictReader((out / "estimates" / "de-ekf.csv").open()))
    assert len(rows) == 1000 * 5
    ref = run_seed(ScenarioConfig(p=0.5), 3, ["de-ekf"]).methods["de-ekf"].states
    got = np.array([[float(row[c]) for c in STATE_COLUMNS] for row in rows]).reshape(1000, 5, 9)
    assert np.array_equal(got, ref)  # written with full precision
    assert not (out / "estimates" / "dr.csv").exists()


def test_sweep_writes_error_against_p(tmp_path):
    out = tmp_path / "sweep"
    r = swarmloc("sim", "--seeds", "0:2", "--steps", "100", "--sweep-p", "0.2:0.6:0.2", "--out", str(out), "--jobs", "2",
                 "--fusion", "split-ci")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert [row["p"] for row in summary["sweep"]] == [0.2, 0.4, 0.6]
    assert tuple(summary["sweep"][0]["methods"]) == ("dr", "l-ekf", "de-split-ci", "c-ekf")
    assert (out / "plots" / "error_vs_p.png").stat().st_size > 0


def test_config_file_then_flags(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"robots": 3, "steps": 50, "p": 0.9}))
    out = tmp_path / "run"
    r = swarmloc("sim", "--config", str(cfg), "--p", "0.4", "--seeds", "1", "--out", str(out), "--no-plots", "--no-csv", "--quiet")
    assert r.returncode == 0, r.stderr
    used = json.loads((out / "config.json").read_text())["config"]
    assert (used["robots"], used["steps"], used["p"]) == (3, 50, 0.4)
    assert not (out / "plots").exists()
    assert not (out / "estimates").exists() and not (out / "truth.csv").exists()
    assert (out / "summary.json").exists()
    assert r.stdout == ""


def test_refuses_to_overwrite_a_run(tmp_path):
    out = tmp_path / "run"
    args = ("sim", "--seeds", "1", "--steps", "20", "--out", str(out), "--no-plots", "--quiet")
    assert swarmloc(*args).returncode == 0
    again = swarmloc(*args)
    assert again.returncode == 1 and "already holds a run" in again.stderr
    assert swarmloc(*args, "--force").returncode == 0


@pytest.mark.parametrize(
    "args",
    [
        ["sim", "--seeds", "x"],
        ["sim", "--seeds", "5:2"],
        ["sim", "--seeds", "-1"],
        ["sim", "--methods", "foo"],
        ["sim", "--p", "2"],
        ["sim", "--p", "abc"],
        ["sim", "--dt-s", "nan"],
        ["sim", "--robots", "0"],
        ["sim", "--scenario", "nope"],
        ["sim", "--config", "/no/such/file.json"],
        ["sim", "--sweep-p", "1:0:0.1"],
        ["sim", "--sweep-p", "0.1:0.5:nan"],
        ["sim", "--sweep-p", "0:1:1e-9"],
        ["sim", "--jobs", "-3"],
        ["sim", "--no-such-flag"],
        ["nope"],
    ],
)
def test_bad_arguments_print_one_line_and_exit_1(args, tmp_path):
    r = swarmloc(*args, "--out", str(tmp_path / "x")) if args[0] == "sim" else swarmloc(*args)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "error" in lines[0] and "Traceback" not in r.stderr


@pytest.mark.parametrize(
    "text",
    [
        "{not json",
        "[1, 2]",
        json.dumps({"robotz": 3}),
        json.dumps({"robots": "five"}),
        json.dumps({"scenario": 3}),
        '{"range_std_m": Infinity}',
        json.dumps({"area_width_m": 1e308}),
        json.dumps({"init_err_pos_std_m": 0.0}),
    ],
)
def test_bad_config_file_content(tmp_path, text):
    cfg = tmp_path / "c.json"
    cfg.write_text(text)
    r = swarmloc("sim", "--config", str(cfg), "--out", str(tmp_path / "x"), "--steps", "20", "--seeds", "0")
    assert r.returncode == 1, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr


def test_non_utf8_config_and_unwritable_out(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_bytes(b"\xff\xfe{}")
    r = swarmloc("sim", "--config", str(cfg), "--out", str(tmp_path / "x"))
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = swarmloc("sim", "--seeds", "0", "--steps", "10", "--out", str(blocker / "run"))
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_a_runs_config_json_can_be_passed_back(tmp_path):
    first = tmp_path / "a"
    assert swarmloc("sim", "--seeds", "2", "--steps", "30", "--robots", "3", "--out", str(first), "--quiet", "--no-plots").returncode == 0
    second = tmp_path / "b"
    r = swarmloc("sim", "--config", str(first / "config.json"), "--seeds", "2", "--out", str(second), "--quiet", "--no-plots")
    assert r.returncode == 0, r.stderr
    a = json.loads((first / "summary.json").read_text())["methods"]
    b = json.loads((second / "summary.json").read_text())["methods"]
    assert a == b


def test_file_and_flags_are_checked_together(tmp_path):
    """A file setting that is only valid with a flag's value is accepted."""
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"v_mps": 1.5}))  # too fast to steer inside the default margin
    args = ("sim", "--config", str(cfg), "--seeds", "0", "--steps", "20", "--no-plots", "--quiet")
    assert swarmloc(*args, "--out", str(tmp_path / "a")).returncode == 1
    assert swarmloc(*args, "--border", "none", "--out", str(tmp_path / "b")).returncode == 0


def test_force_leaves_only_the_new_run(tmp_path):
    out = tmp_path / "run"
    assert swarmloc("sim", "--seeds", "0", "--steps", "20", "--out", str(out), "--quiet").returncode == 0
    assert (out / "estimates" / "c-ekf.csv").exists()
    r = swarmloc("sim", "--seeds", "1", "--steps", "20", "--methods", "dr", "--no-csv", "--no-plots", "--out", str(out), "--force", "--quiet")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "summary.json", "summary.md"]


def test_the_launchers_child_command_lines_parse_as_their_commands(tmp_path):
    """The launcher builds its children's flags with typed helpers
    (swarmloc.launch.children); the real parser reads back what they meant."""
    from protocol.session import ZenohOptions
    from swarmloc.cli import build_parser
    from swarmloc.launch import children

    parser = build_parser()
    run = children.RunArgs(tmp_path / "scenario.json", 7, "lab", ("launcher", "viewer"))
    zenoh = ZenohOptions("peer", ("tcp/127.0.0.1:7001",), ("tcp/127.0.0.1:7002", "tcp/127.0.0.1:7003"))
    a = parser.parse_args(children.agent_argv(run, "r2", tmp_path / "r2.json", zenoh, 0.025))
    assert (a.command, a.id, a.seed, a.team, a.config, a.report) == \
        ("agent", "r2", 7, "lab", tmp_path / "scenario.json", tmp_path / "r2.json")
    assert (a.observers, a.exit_with_parent, a.reply_timeout_s) == ("launcher,viewer", True, 0.025)
    assert (a.mode, a.listen, a.connect) == ("peer", ["tcp/127.0.0.1:7001"], ["tcp/127.0.0.1:7002", "tcp/127.0.0.1:7003"])
    assert parser.parse_args(children.agent_argv(run, "r2", tmp_path / "r2.json", zenoh, None)).reply_timeout_s is None
    s = parser.parse_args(children.simhub_argv(run, "realtime", 0.5, 30.0, 4.0, tmp_path / "s.json", zenoh))
    assert (s.command, s.run_mode, s.speed, s.startup_timeout_s, s.barrier_timeout_s, s.seed, s.team) == \
        ("simhub", "realtime", 0.5, 30.0, 4.0, 7, "lab")
    v = parser.parse_args(children.viewer_argv(run, tmp_path / "r.rrd", "id-1", tmp_path / "v.json", zenoh,
                                               "rerun+http://127.0.0.1:1/proxy"))
    assert (v.command, v.save, v.recording_id, v.rerun_connect, v.team) == \
        ("viewer", tmp_path / "r.rrd", "id-1", "rerun+http://127.0.0.1:1/proxy", "lab")
    assert parser.parse_args(children.viewer_argv(run, tmp_path / "r.rrd", "id", tmp_path / "v.json", zenoh,
                                                  None)).rerun_connect is None
    replay = children.ReplayArgs(tmp_path / "log", "stationary", 60.0, ("robot2",), "lab", ("launcher",),
                                 tmp_path / "filter.json")
    h = parser.parse_args(children.log_simhub_argv(replay, "lockstep", 1.0, 30.0, 4.0, tmp_path / "s.json", zenoh))
    assert (h.command, h.source, h.anchors, h.until_s, h.blind, h.run_mode, h.team) == \
        ("simhub", f"mrclam:{tmp_path / 'log'}", "stationary", 60.0, "robot2", "lockstep", "lab")
    t = parser.parse_args(children.timed_agent_argv(replay, "robot1", ("robot1", "robot2"), tmp_path / "lm.dat",
                                                    tmp_path / "a.json", zenoh, None))
    assert (t.command, t.id, t.cfg_robot_ids, t.anchors, t.landmark_file, t.lockstep, t.reply_timeout_s) == \
        ("agent", "robot1", "robot1,robot2", "stationary", tmp_path / "lm.dat", True, None)
    assert t.filter_config == h.filter_config == tmp_path / "filter.json"
    t = parser.parse_args(children.timed_agent_argv(replay, "robot1", ("robot1", "robot2"), tmp_path / "lm.dat",
                                                    tmp_path / "a.json", zenoh, 0.5))
    assert (t.lockstep, t.reply_timeout_s) == (False, 0.5)
    lv = parser.parse_args(children.log_viewer_argv(("robot1", "robot2"), tmp_path / "lm.dat", "lab", tmp_path / "r.rrd",
                                                    "id", tmp_path / "v.json", zenoh, None))
    assert (lv.command, lv.cfg_robot_ids, lv.landmark_file) == ("viewer", "robot1,robot2", tmp_path / "lm.dat")
    r = parser.parse_args(children.router_argv(ZenohOptions("router", ("tcp/127.0.0.1:7447",), ())))
    assert (r.command, r.mode, r.listen, r.exit_with_parent) == ("router", "router", ["tcp/127.0.0.1:7447"], True)



def test_ctrl_c_on_a_sim_with_worker_processes_says_one_line_and_exits_130(tmp_path):
    """Ctrl-C reaches the whole process group: the workers leave it to the parent."""
    import signal
    import threading

    p = subprocess.Popen([str(Path(sys.executable).with_name("swarmloc")), "sim", "--seeds", "0:2000", "--jobs", "2",
                          "--no-csv", "--no-plots", "--out", str(tmp_path / "run")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    err = bytearray()
    first_seed_done = threading.Event()

    def read() -> None:
        while chunk := p.stderr.read1(4096):
            err.extend(chunk)
            if b" 1/2000" in err or b" 2/2000" in err:  # the progress bar: the workers are at work
                first_seed_done.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert first_seed_done.wait(120), err.decode()
        workers = [c for c in _children(p.pid) if b"resource_tracker" not in Path(f"/proc/{c}/cmdline").read_bytes()]
        assert len(workers) == 2
        # Each ignores SIGINT (a worker hit by Ctrl-C mid-seed would print its own traceback, if it got to).
        assert all(_ignores_sigint(c) for c in workers)
        os.killpg(p.pid, signal.SIGINT)
        p.wait(timeout=60)
        reader.join(timeout=10)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 130
    lines = [ln for ln in err.decode().replace("\r", "\n").splitlines() if ln.strip() and not ln.startswith("seeds [")]
    assert lines == ["swarmloc sim: interrupted"], err.decode()


def _children(pid: int) -> list[int]:
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def _ignores_sigint(pid: int) -> bool:
    import signal

    status = Path(f"/proc/{pid}/status").read_text()
    ignored = int(next(ln for ln in status.splitlines() if ln.startswith("SigIgn:")).split()[1], 16)
    return bool(ignored >> (signal.SIGINT - 1) & 1)


def test_a_broken_zenoh_config_and_a_missing_one_are_said_in_one_line_without_rust_paths(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", listen: { endpoints: [ "tcp/127.0.0.1:7447" ] \n')
    for path, why in ((bad, "at line:column 1:40: "), (tmp_path / "none.json5", "No such file or directory")):
        for args in (("health", "--id", "r1", "--zenoh-config", str(path)), ("router", "--config", str(path))):
            r = swarmloc(*args, timeout=60)
            assert r.returncode == 1
            [line] = r.stderr.splitlines()  # Zenoh's own words follow; their wording is Zenoh's to change
            assert line.startswith(f"swarmloc {args[0]}: error: cannot load zenoh config {path}: {why}"), line
            assert ".rs" not in line and "-->" not in line, line


def test_certs_refuses_a_robot_named_twice_or_no_robot_in_one_line_and_writes_nothing(tmp_path):
    for ids, why in (("r1,r2,r1", "the team lists r1 more than once"), (",", "a team needs at least one robot")):
        r = swarmloc("certs", "--out", str(tmp_path / "pki"), "--robot-ids", ids)
        assert r.returncode == 1 and r.stderr.splitlines() == [f"swarmloc certs: error: --robot-ids: {why}"]
        assert not (tmp_path / "pki").exists()


def test_view_refuses_a_file_that_is_no_recording_and_a_folder_without_one_in_one_line(tmp_path):
    notes = tmp_path / "notes.json"
    notes.write_text("{}")
    for target, why in ((notes, f"{notes} is not a Rerun recording (an .rrd file starts with RRF)"),
                        (tmp_path, f"no recording at {tmp_path / 'recording.rrd'} (run `swarmloc swarm --rerun save` "
                                   "first)")):
        r = swarmloc("view", str(target), timeout=60)
        assert r.returncode == 1 and r.stderr.splitlines() == [f"swarmloc view: error: {why}"]


def test_collect_with_no_simhub_says_so_and_writes_no_summary(tmp_path):
    out = tmp_path / "run"
    r = swarmloc("collect", "--out", str(out), "--team", "nobody-here", "--startup-timeout-s", "1", timeout=60)
    assert r.returncode == 1 and r.stdout == ""
    assert r.stderr.splitlines()[-1] == "collect: no simhub came within 1 s"
    assert not (out / "summary.json").exists() and not (out / "run.json").exists()


def test_collect_live_with_no_agent_says_so_and_exits_1(tmp_path):
    out = tmp_path / "run"
    r = swarmloc("collect", "--live", "--out", str(out), "--robot-ids", "a,b", "--team", "nobody-here",
                 "--startup-timeout-s", "1", "--no-plots", timeout=60)
    assert r.returncode == 1
    assert r.stderr.splitlines()[-1] == "collect: no agent of team swarmloc/nobody-here came within 1 s"
    assert not (out / "summary.json").exists() and not (out / "estimates").exists()


def test_collect_into_a_folder_that_holds_a_run_refuses_and_keeps_it(tmp_path):
    """It deleted the earlier run's summary and reports before it tried to connect, and then failed."""
    out = tmp_path / "run"
    (out / "agents").mkdir(parents=True)
    kept = {out / "summary.json": "{}", out / "simhub.json": "{}", out / "agents" / "r1.json": "{}"}
    for path, text in kept.items():
        path.write_text(text)
    r = swarmloc("collect", "--out", str(out), "--team", "nobody-here", "--startup-timeout-s", "1", timeout=60)
    assert r.returncode == 1 and r.stderr.splitlines() == [
        f"swarmloc collect: error: {out} already holds a run (summary.json); pick another --out or add --force"]
    assert all(path.read_text() == text for path, text in kept.items())
    # What the earlier run wrote goes, so that none of it passes for this run's; what the team's other processes
    # may be writing or reading in the folder already (the viewer's recording, the certificates) stays.
    earlier = [out / "estimates" / "de-ci.csv", out / "plots" / "trajectory.png", out / "truth.csv", out / "run.json"]
    others = [out / "recording.rrd", out / "security" / "ca.pem"]
    for path in earlier + others:
        path.parent.mkdir(exist_ok=True)
        path.write_text("earlier")
    forced = swarmloc("collect", "--out", str(out), "--team", "nobody-here", "--startup-timeout-s", "1", "--force",
                      timeout=60)
    assert forced.stderr.splitlines()[-1] == "collect: no simhub came within 1 s"
    assert not (out / "summary.json").exists() and not (out / "agents" / "r1.json").exists()
    assert not any(path.exists() for path in earlier) and not (out / "plots").exists()
    assert all(path.read_text() == "earlier" for path in others)


@pytest.mark.parametrize("args, line", [
    (["sim", "--robot-ids", "a", "b"], "swarmloc sim: error: unrecognized arguments: b (see swarmloc sim --help)"),
    (["--bogus"], "swarmloc: error: unrecognized arguments: --bogus (see swarmloc --help)"),
    (["swarm", "--team", "a/b"], "swarmloc swarm: error: --team: invalid team name 'a/b': use 1-64 letters, digits, "
                                 "'_' or '-', starting with a letter or digit")])
def test_a_mistake_is_said_in_the_name_of_its_command_and_of_what_it_names(args, line):
    r = swarmloc(*args, timeout=60)
    assert r.returncode == 1 and r.stderr.splitlines() == [line]


@pytest.mark.parametrize("flags, line", [
    # It wrote a router that listens on 127.0.0.1 only, which no robot on another host reaches.
    (["--router", "tls/10.0.0.5:7447"], "the router at tls/10.0.0.5:7447 is to be reached beyond loopback, but it "
                                        "would listen on 127.0.0.1 only: add --allow-remote"),
    (["--router", "tcp/7447"], "--router 'tcp/7447' is not an endpoint: use e.g. tls/10.0.0.5:7447"),
    # Both went into every certificate's names.
    (["--host", ""], "--host '' is neither a host name nor an address"),
    (["--host", "bad name!"], "--host 'bad name!' is neither a host name nor an address")])
def test_certs_refuses_a_team_its_robots_could_not_reach_or_name_in_one_line(tmp_path, flags, line):
    r = swarmloc("certs", "--out", str(tmp_path / "team"), "--robot-ids", "r1,r2", *flags, timeout=60)
    assert r.returncode == 1 and r.stderr.splitlines() == [f"swarmloc certs: error: {line}"]
    assert not (tmp_path / "team").exists()


def test_a_process_given_another_ones_config_or_a_config_whose_files_are_gone_says_so_in_one_line(tmp_path):
    """Each of these waited in silence: another robot's certificate or another
    team's name is dropped by the router's access control; a TLS file that is
    not there made Zenoh say, after 10 s, only that it could not connect."""
    team = tmp_path / "team"
    assert swarmloc("certs", "--out", str(team), "--robot-ids", "r1,r2", timeout=60).returncode == 0
    common = ["--robot-ids", "r1,r2", "--startup-timeout-s", "1"]
    edited = team / "r2-edited.json5"
    edited.write_text((team / "r2.json5").read_text().replace(str(team / "r2.pem"), str(team / "r1.pem"))
                      .replace(str(team / "r2.key"), str(team / "r1.key")))
    for argv, line in (
            (["agent", "--id", "r2", "--robot-ids", "r1,r2", "--zenoh-config", str(team / "r1.json5")],
             f"swarmloc agent: error: {team / 'r1.json5'} is the config file of 'r1', not of 'r2': start r2 with "
             "its own (its certificate is in its name)"),
            (["simhub", *common, "--team", "other", "--zenoh-config", str(team / "simhub.json5")],
             f"swarmloc simhub: error: {team / 'simhub.json5'} is for team 'team', not 'other': give --team team "
             "or the config file of team other"),
            (["viewer", "--save", str(tmp_path / "x.rrd"), "--robot-ids", "r1,r2", "--zenoh-config",
              str(team / "simhub.json5")],
             f"swarmloc viewer: error: {team / 'simhub.json5'} is the config file of 'simhub', not of 'viewer': "
             "start viewer with its own (its certificate is in its name)"),
            # Its paths edited to files copied from another robot.
            (["agent", "--id", "r2", "--robot-ids", "r1,r2", "--zenoh-config", str(edited)],
             f"swarmloc agent: error: {edited} names connect_certificate {team / 'r1.pem'}, whose common name is "
             "'r1', not 'r2': that is r1's certificate, and the team's access control would drop all that r2 sends")):
        r = swarmloc(*argv, timeout=60)
        assert r.returncode == 1 and r.stderr.splitlines() == [line]
    (team / "ca.pem").unlink()
    r = swarmloc("agent", "--id", "r1", "--robot-ids", "r1,r2", "--zenoh-config", str(team / "r1.json5"), timeout=60)
    assert r.returncode == 1 and r.stderr.splitlines() == [
        f"swarmloc agent: error: {team / 'r1.json5'} names root_ca_certificate {team / 'ca.pem'}, which is not there"]
