"""The ``swarmloc`` command line. argparse lives here only.

Known errors become one line on stderr and exit code 1, not a traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import NoReturn, Sequence

from simhub.config import SCENARIOS, ConfigError, ScenarioConfig, config_from_mapping, read_config_file
from swarmloc import __version__
from swarmloc.methods import METHODS

EXIT_USAGE = 1
MAX_SWEEP_VALUES = 1000


class CliError(Exception):
    """A mistake on the command line or in its inputs: one line, exit 1."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def parse_seeds(text: str) -> tuple[int, ...]:
    """'3' -> (3,), '0:10' -> 0..9, '1,4,7' -> (1, 4, 7)."""
    try:
        if ":" in text:
            start_s, stop_s = text.split(":")
            start, stop = int(start_s), int(stop_s)
            if stop <= start:
                raise CliError(f"--seeds {text!r}: the range START:STOP needs STOP > START")
            seeds = tuple(range(start, stop))
        else:
            seeds = tuple(int(s) for s in text.split(","))
    except ValueError:
        raise CliError(f"--seeds {text!r}: use N, START:STOP or N,M,...") from None
    if any(s < 0 for s in seeds):
        raise CliError(f"--seeds {text!r}: seeds must be >= 0")
    if len(set(seeds)) != len(seeds):
        raise CliError(f"--seeds {text!r}: a seed is listed twice")
    return seeds


def parse_sweep(text: str) -> tuple[float, ...]:
    """'0.1:1.0:0.1' -> 0.1, 0.2, ..., 1.0 (the stop is included)."""
    try:
        start, stop, step = (float(v) for v in text.split(":"))
    except ValueError:
        raise CliError(f"--sweep-p {text!r}: use START:STOP:STEP, e.g. 0.1:1.0:0.1") from None
    if not (0.0 <= start <= stop <= 1.0) or not (step > 0 and math.isfinite(step)):
        raise CliError(f"--sweep-p {text!r}: need 0 <= START <= STOP <= 1 and a finite STEP > 0")
    if (stop - start) / step > MAX_SWEEP_VALUES:
        raise CliError(f"--sweep-p {text!r}: more than {MAX_SWEEP_VALUES} values of p")
    n = int(math.floor((stop - start) / step + 1e-9)) + 1
    return tuple(round(start + k * step, 10) for k in range(n))


def _add_scenario_flags(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("scenario (defaults: the paper's experiment; a --config file overrides them, flags override both)")
    defaults = ScenarioConfig()
    for f in dataclasses.fields(ScenarioConfig):
        meta = f.metadata
        default = getattr(defaults, f.name)
        unit = f" [{meta['unit']}]" if meta.get("unit") else ""
        kind = type(default)
        group.add_argument(
            "--" + f.name.replace("_", "-"),
            dest="cfg_" + f.name,
            type=_finite_float if kind is float else kind,
            choices=meta.get("choices"),
            default=None,
            metavar=kind.__name__.upper() if not meta.get("choices") else None,
            help=f"{meta['help']}{unit} (default: {default})".replace("%", "%%"),
        )


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="swarmloc",
        description="Decentralized cooperative localization of robot teams (Han et al., DE-EKF).",
    )
    parser.add_argument("--version", action="version", version=f"swarmloc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sim = sub.add_parser(
        "sim",
        help="run a simulated scenario for the chosen methods over many seeds, in one process per seed",
        description=(
            "Simulate a scenario and compare localization methods on the same event stream: "
            "dr (dead reckoning), l-ekf (4 known landmarks), de-ekf (the paper's decentralized EKF) "
            "and c-ekf (a centralized joint EKF, the accuracy reference). Writes a run folder with "
            "config.json, summary.json, summary.md, truth.csv, estimates/<method>.csv, "
            "errors/<method>.csv and plots/*.png."
        ),
    )
    sim.add_argument("--scenario", choices=sorted(SCENARIOS), default="paper", help="named scenario (default: paper)")
    sim.add_argument("--config", type=Path, metavar="FILE.json", help="JSON object of scenario settings, e.g. {\"robots\": 8}")
    sim.add_argument("--seeds", default="0:20", help="seeds: N, START:STOP (STOP excluded) or N,M,... (default: 0:20)")
    sim.add_argument("--methods", default="all", help=f"comma-separated subset of {','.join(METHODS)}, or all (default: all)")
    sim.add_argument("--out", type=Path, metavar="DIR", help="run folder to write (default: runs/sim-<time>)")
    sim.add_argument("--force", action="store_true", help="overwrite a run folder that already holds a summary")
    sim.add_argument("--jobs", type=int, default=0, help="worker processes, one seed each (default: 0 = one per core)")
    sim.add_argument("--sweep-p", metavar="START:STOP:STEP", help="run every p in this range (stop included) and plot error against p")
    sim.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    sim.add_argument("--no-csv", action="store_true", help="skip truth.csv, estimates/ and errors/ (for runs over many seeds)")
    sim.add_argument("--quiet", action="store_true", help="no progress bar and no table on stdout")
    _add_scenario_flags(sim)
    return parser


def _scenario_config(args: argparse.Namespace) -> ScenarioConfig:
    from_file = read_config_file(args.config) if args.config is not None else {}
    flags = {
        f.name: getattr(args, "cfg_" + f.name)
        for f in dataclasses.fields(ScenarioConfig)
        if getattr(args, "cfg_" + f.name) is not None
    }
    source = "the command line" + (f" and {args.config}" if from_file else "")
    return config_from_mapping(SCENARIOS[args.scenario], {**from_file, **flags}, source)


def _cmd_sim(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from swarmloc.simrun import SimRequest, parse_methods, print_summary, run_sim

    config = _scenario_config(args)
    try:
        methods = parse_methods(args.methods, METHODS)
    except ValueError as exc:
        raise CliError(f"--methods: {exc}") from None
    if args.jobs < 0:
        raise CliError("--jobs must be >= 0")
    out = args.out or Path("runs") / time.strftime("sim-%Y%m%d-%H%M%S")
    if (out / "summary.json").exists() and not args.force:
        raise CliError(f"{out} already holds a run (summary.json); pick another --out or add --force")
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out} exists and is not a folder")
    req = SimRequest(
        scenario_name=args.scenario,
        config=config,
        seeds=parse_seeds(args.seeds),
        methods=methods,
        out_dir=out,
        jobs=args.jobs,
        sweep_p=parse_sweep(args.sweep_p) if args.sweep_p else (),
        plots=not args.no_plots,
        csv=not args.no_csv,
        progress=not args.quiet,
        command=("swarmloc", *argv),
    )
    summary = run_sim(req)
    if not args.quiet:
        print_summary(summary)
        print(f"run folder: {out}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        return _cmd_sim(args, argv)
    except (CliError, ConfigError) as exc:
        print(f"swarmloc {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        where = f" {exc.filename}" if exc.filename else ""
        print(f"swarmloc {args.command}: error:{where}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"swarmloc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
