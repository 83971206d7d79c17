"""The graphcal command line: parse, call the library, render. Errors become one red line, exit 1.

Every text that carries user data (messages, paths, names) is printed literally: rich would read
"[frame]" in a message as markup and drop it, so such text goes through :func:`escape`.
"""

from __future__ import annotations

import functools
import gc
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from enum import Enum
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.text import Text

from graphcal import __version__
from graphcal.errors import GraphcalError, OutputError

app = typer.Typer(
    name="graphcal",
    help="Factor-graph boresight calibration and strip adjustment for mobile laser scanning.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
err_console = Console(stderr=True)
REPO_CONFIGS = Path(__file__).resolve().parent.parent / "configs"


class Mode(str, Enum):
    joint = "joint"
    boresight_only = "boresight-only"
    strip = "strip"


class Optimizer(str, Enum):
    isam2 = "isam2"
    lm = "lm"


class _Ui:
    """Terminal output for one command: --quiet silences all but errors, --verbose adds detail."""

    def __init__(self, quiet: bool, verbose: bool) -> None:
        self.quiet, self.verbose = quiet, verbose
        self.console = Console(quiet=quiet, highlight=False)

    def say(self, text: str) -> None:
        """Print rich markup; escape() every user text inside it."""
        self.console.print(text)

    def detail(self, text: str) -> None:
        """Print a plain text, dimmed, with --verbose."""
        if self.verbose:
            self.console.print(Text(text, style="dim"))

    @contextmanager
    def progress(self, title: str) -> Iterator:
        if self.quiet:
            yield lambda msg, frac: None
            return
        with Progress(SpinnerColumn(), TextColumn("[bold]{task.description}"), BarColumn(),
                      TimeElapsedColumn(), console=self.console, transient=not self.verbose) as p:
            task = p.add_task(escape(title), total=1.0)

            def update(msg: str, frac: float) -> None:
                p.update(task, description=escape(f"{title}: {msg}"),
                         completed=min(max(frac, 0.0), 1.0))
                if self.verbose:
                    p.console.print(Text(msg, style="dim"))

            yield update
            p.update(task, completed=1.0)


def _print_error(exc: GraphcalError) -> None:
    """The one red line of a user error: "error:" in red, then the message exactly as written
    (control characters, e.g. of a file name, shown as escapes: the line stays one line)."""
    message = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(exc))
    err_console.print(Text.assemble(("error:", "red"), " ", message), highlight=False,
                      soft_wrap=True)


def _interruptible(command):
    """How a command ends early. A GraphcalError: its one red line, exit 1. Ctrl-C: say that
    nothing half-written was left (every output goes through a temporary file that is renamed
    when whole), exit 130. Typer alone would print a traceback or exit silently."""

    @functools.wraps(command)
    def run(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except GraphcalError as exc:
            _print_error(exc)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            err_console.print("[red]interrupted:[/red] no partial output was left behind")
            raise typer.Exit(130) from None

    return run


def _version(value: bool) -> None:
    if value:
        typer.echo(f"graphcal {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Optional[bool] = typer.Option(
        None, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """graphcal: boresight and trajectory from plane patches, with no test field."""


def prepare_out_dir(out: Path, force: bool, inputs: list[Path], into_input: bool = False) -> Path:
    """Refuse an output folder that holds files (without --force) or is an input folder."""
    out = out.resolve()
    if not into_input:
        for folder in {p.resolve().parent for p in inputs}:
            if out == folder:
                raise OutputError(f"{out}: is the input folder; choose another --out (or pass "
                                  "--into-input to write beside the inputs)")
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder; choose another --out")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise OutputError(f"{out}: exists and is not empty; pass --force to overwrite its outputs")
    out.mkdir(parents=True, exist_ok=True)
    return out


def _recorder(out: Path, enabled: bool, spawn: bool, connect: Optional[str]):
    if not (enabled or spawn or connect):
        from graphcal.recording import Recorder

        return Recorder()  # records nothing, and rerun is never imported
    if spawn or connect:  # a viewer watches the solve live
        from graphcal.rerun_bridge import RerunRecorder

        return RerunRecorder.spawn() if spawn else RerunRecorder.connect(connect)
    from graphcal.recording import DeferredRecorder

    def to_file():
        from graphcal.rerun_bridge import RerunRecorder

        return RerunRecorder.to_file(out / "graphcal.rrd")

    # a file: written at the end, so rerun is not imported beside the solve's peak
    return DeferredRecorder(to_file, out / "graphcal.rrd")


def _project_inputs(project) -> list[Path]:
    cfg = project.config
    paths = [project.path, project.resolve(cfg.trajectory.path)]
    for sc in cfg.scanner:
        paths += [project.resolve(r) for r in sc.runs or []]
        if sc.scans is not None:
            paths.append(project.resolve(sc.scans))
    return paths


def run_calibration(project_path: Path, out: Path, mode: Optional[str], ui: _Ui, *, force: bool,
                    optimizer: Optional[str] = None, rerun: Optional[bool] = None,
                    spawn: bool = False, connect: Optional[str] = None,
                    calibration: Optional[Path] = None, export_points: bool = False,
                    into_input: bool = False, tiles: Optional[bool] = None,
                    scheduler: Optional[str] = None, add: Optional[list[Path]] = None,
                    check: Optional[Callable] = None):
    """Shared by calibrate, adjust and demo: solve, then write every output.

    mode, optimizer, rerun, tiles and scheduler override the project's [solver] mode /
    optimizer, [output] rerun and [tiles] enabled / scheduler only when given (not None), so
    config_effective.json holds what was run. A scheduler turns the tiles on.
    Returns the result, the files written and ``check(calibration)`` (None without a check):
    the calibration itself (the drive's points, the problem) is let go before the rerun
    recording is written, so the two never take memory at once.
    """
    from graphcal.api import load_project, mounting_from_result, write_outputs
    from graphcal.pipeline import calibrate

    solver = {k: v for k, v in (("mode", mode), ("optimizer", optimizer)) if v is not None}
    output = {} if rerun is None else {"rerun": rerun}
    tiling = {k: v for k, v in (("enabled", tiles if scheduler is None else True),
                                ("scheduler", scheduler)) if v is not None}
    overrides = {k: v for k, v in (("solver", solver), ("output", output), ("tiles", tiling))
                 if v}
    project = load_project(project_path, overrides)
    mode = project.config.solver.mode
    boresight = lever = added = None
    if calibration is not None:
        boresight, lever = mounting_from_result(calibration, project)
    if add:
        from graphcal.incremental import Added, load_state

        added = Added(load_state(calibration), list(add))
        added.paths(project)  # checked before anything is written
    out = prepare_out_dir(out, force, _project_inputs(project), into_input)
    recorder = _recorder(out, project.config.output.rerun, spawn, connect)
    with recorder:
        with ui.progress(f"graphcal {mode}") as progress:
            calib = calibrate(project, mode, recorder=recorder, progress=progress,
                              boresight_deg=boresight, lever_arm=lever, added=added)
            progress("writing outputs", 0.95)
            written = write_outputs(calib, out, export_points=export_points)
            checked = None if check is None else check(calib)
        result = calib.result
        del calib
        gc.collect()
    if recorder.path is not None:
        written.append(recorder.path)
    return result, written, checked


def _print_protocol(ui: _Ui, result) -> None:
    from graphcal.terminal import render_protocol

    if not ui.quiet:
        render_protocol(result, ui.console)


def _print_written(ui: _Ui, out: Path, written: list[Path]) -> None:
    ui.say(f"[green]written to {escape(str(out))}[/green]: "
           + escape(", ".join(p.name for p in written)))
    if any(p.suffix == ".rrd" for p in written):
        ui.say(escape(f"open the recording with: rerun {out / 'graphcal.rrd'}"))


_TILES = typer.Option(None, "--tiles/--no-tiles", show_default=False,
                      help="Run the association on Dask tiles (default: the project's "
                           "tiles.enabled).")
_SCHEDULER = typer.Option(None, "--scheduler", metavar="ADDRESS",
                          help="A running dask.distributed scheduler (tcp://host:8786) for the "
                               "tiles; without it a local cluster.")
_QUIET = typer.Option(False, "--quiet", "-q", help="Print nothing but errors.")
_VERBOSE = typer.Option(False, "--verbose", "-v", help="Print each step and its timing.")
_FORCE = typer.Option(False, "--force", help="Overwrite the outputs in an existing --out folder.")
_SPAWN = typer.Option(False, "--rerun-spawn", help="Stream the recording to a new rerun viewer.")
_CONNECT = typer.Option(None, "--rerun-connect", metavar="URL",
                        help="Stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.")
_NO_RERUN = typer.Option(None, "--rerun/--no-rerun", show_default=False,
                         help="Write DIR/graphcal.rrd (default: the project's output.rerun).")


@app.command("calibrate")
@_interruptible
def calibrate_cmd(
    project: Path = typer.Argument(..., help="Project file (TOML, see README)."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder."),
    mode: Optional[Mode] = typer.Option(
        None, "--mode",
        help="joint | boresight-only | strip (default: the project's solver.mode)."),
    optimizer: Optional[Optimizer] = typer.Option(
        None, "--optimizer", help="isam2 | lm (default: the project's solver.optimizer)."),
    export_points: bool = typer.Option(False, "--export-points",
                                       help="Also write the corrected LAS/LAZ of every run."),
    force: bool = _FORCE, rerun: Optional[bool] = _NO_RERUN, rerun_spawn: bool = _SPAWN,
    rerun_connect: Optional[str] = _CONNECT,
    into_input: bool = typer.Option(False, "--into-input", help="Allow --out to be the input folder."),
    tiles: Optional[bool] = _TILES, scheduler: Optional[str] = _SCHEDULER,
    quiet: bool = _QUIET, verbose: bool = _VERBOSE,
) -> None:
    """Estimate the boresight (and trajectory corrections) from plane patches."""
    ui = _Ui(quiet, verbose)
    result, written, _ = run_calibration(
        project, out, mode.value if mode else None, ui, force=force,
        optimizer=optimizer.value if optimizer else None, rerun=rerun, spawn=rerun_spawn,
        connect=rerun_connect, export_points=export_points, into_input=into_input,
        tiles=tiles, scheduler=scheduler)
    _print_protocol(ui, result)
    _print_written(ui, out, written)


@app.command("adjust")
@_interruptible
def adjust_cmd(
    project: Path = typer.Argument(..., help="Project file (TOML)."),
    calibration: Path = typer.Option(..., "--calibration", "-c",
                                     help="calibration.json of an earlier `graphcal calibrate`."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder."),
    optimizer: Optional[Optimizer] = typer.Option(
        None, "--optimizer", help="isam2 | lm (default: the project's solver.optimizer)."),
    force: bool = _FORCE, rerun: Optional[bool] = _NO_RERUN, rerun_spawn: bool = _SPAWN,
    rerun_connect: Optional[str] = _CONNECT,
    into_input: bool = typer.Option(False, "--into-input", help="Allow --out to be the input folder."),
    tiles: Optional[bool] = _TILES, scheduler: Optional[str] = _SCHEDULER,
    add: Optional[list[Path]] = typer.Option(
        None, "--add", metavar="RUN",
        help="A run file of the project to add to the adjustment stored beside --calibration "
             "(its adjustment_state.npz); repeat for more. Only the added files are read."),
    quiet: bool = _QUIET, verbose: bool = _VERBOSE,
) -> None:
    """Strip adjustment with a fixed calibration: corrected LAS/LAZ per run and a corrected SBET."""
    ui = _Ui(quiet, verbose)
    result, written, _ = run_calibration(
        project, out, "strip", ui, force=force, optimizer=optimizer.value if optimizer else None,
        rerun=rerun, spawn=rerun_spawn, connect=rerun_connect, calibration=calibration,
        export_points=True, into_input=into_input, tiles=tiles, scheduler=scheduler, add=add)
    _print_protocol(ui, result)
    _print_written(ui, out, written)


@app.command("simulate")
@_interruptible
def simulate_cmd(
    config: Path = typer.Argument(REPO_CONFIGS / "demo.toml", help="Simulation config (TOML)."),
    out_dir: Path = typer.Argument(Path("sim_out"), help="Output folder."),
    force: bool = _FORCE, quiet: bool = _QUIET, verbose: bool = _VERBOSE,
) -> None:
    """Simulate an urban drive with known truth, written like a real export."""
    from graphcal.simulate.config import load_simulation_config
    from graphcal.simulate.run import simulate

    ui = _Ui(quiet, verbose)
    cfg = load_simulation_config(config)
    out = prepare_out_dir(out_dir, force, [])
    with ui.progress("graphcal simulate") as progress:
        progress(f"simulating {config.name}", 0.1)
        result = simulate(cfg, out)
    unit = "scans" if cfg.lidar is not None else "runs"
    ui.say(f"[green]simulated {sum(result.points_per_run):,} points in "
           f"{len(result.runs)} {unit}[/green] -> {escape(str(result.project))}")


@app.command("report")
@_interruptible
def report_cmd(
    result_dir: Path = typer.Argument(..., help="Folder with calibration.json (or the file)."),
) -> None:
    """Print a stored adjustment protocol again."""
    from graphcal.io.calibration_json import load_result_json
    from graphcal.protocol import protocol_from_json

    typer.echo(protocol_from_json(load_result_json(result_dir)))


@app.command("demo")
@_interruptible
def demo_cmd(
    out: Path = typer.Option(Path("demo_out"), "--out", "-o", help="Output folder."),
    config: Path = typer.Option(REPO_CONFIGS / "demo.toml", "--config", help="Simulation config."),
    force: bool = _FORCE, rerun: Optional[bool] = _NO_RERUN, quiet: bool = _QUIET,
    verbose: bool = _VERBOSE,
) -> None:
    """Simulate configs/demo.toml, calibrate it, and compare with the truth."""
    from graphcal.evaluation import compare_to_truth
    from graphcal.simulate.config import load_simulation_config
    from graphcal.simulate.run import simulate

    ui = _Ui(quiet, verbose)
    out = prepare_out_dir(out, force, [])
    data_dir = out / "data"
    with ui.progress("graphcal demo") as progress:
        progress(f"simulating {config.name}", 0.0)
        sim = simulate(load_simulation_config(config), data_dir)
    ui.say(escape(f"simulated {sum(sim.points_per_run):,} points in {len(sim.runs)} runs -> "
                  f"{data_dir}"))
    result, written, cmp = run_calibration(
        sim.project, out / "calibration", "joint", ui, force=True, rerun=rerun,
        check=lambda calib: compare_to_truth(calib, sim.truth_json))
    _print_protocol(ui, result)
    for name, err in cmp.boresight_error_deg.items():
        ratio = cmp.sigma_ratio[name]
        ui.say(f"[bold]error against truth[/bold] {escape(name)}: roll {err[0]:+.4f}, pitch "
               f"{err[1]:+.4f}, yaw {err[2]:+.4f} deg ({ratio[0]:.1f}, {ratio[1]:.1f}, "
               f"{ratio[2]:.1f} sigma)")
    ui.say(f"trajectory RMS position error: navigation {cmp.trajectory_rms_before_m * 100:.2f} cm"
           f" -> corrected {cmp.trajectory_rms_after_m * 100:.2f} cm")
    _print_written(ui, out / "calibration", written)


@app.command("check")
@_interruptible
def check_cmd(
    project: Path = typer.Argument(..., help="Project file (TOML, see README)."),
    quiet: bool = _QUIET, verbose: bool = _VERBOSE,
) -> None:
    """Read the project and every file it names, and set up the adjustment, without solving."""
    from graphcal.config import load_project
    from graphcal.drive import load_drive
    from graphcal.problem import build_problem

    ui = _Ui(quiet, verbose)
    loaded = load_project(project)
    with ui.progress("graphcal check") as progress:
        drive = load_drive(loaded, progress)
        build_problem(drive, loaded.config.solver.mode)  # node priors: the accuracy file's span
    t = drive.trajectory.time
    accuracy = "" if drive.accuracy is None else f", accuracy of {len(drive.accuracy.time)} epochs"
    ui.console.print(Text(
        f"{project}: ok: trajectory of {len(t)} epochs ({t[0]:.3f} .. {t[-1]:.3f} s){accuracy}, "
        f"{len(drive.runs)} runs of {len(loaded.config.scanner)} scanner(s) with "
        f"{sum(len(r.t) for r in drive.runs):,} points"), soft_wrap=True)


@app.command("config")
def config_cmd() -> None:
    """Print every setting with its default and description."""
    from rich.table import Table

    from graphcal.config import describe_defaults

    table = Table(title="graphcal settings (project file keys)", show_lines=False)
    table.add_column("key", style="cyan", no_wrap=True)
    table.add_column("default")
    table.add_column("description")
    for key, default, description in describe_defaults():  # "[[scanner]].name": literal text
        table.add_row(Text(key), Text(default), Text(description))
    Console(width=160).print(table)


def main() -> None:
    """Entry point: library errors are one red line and exit code 1, never a traceback."""
    try:
        app()
    except GraphcalError as exc:  # raised outside a command (the commands print their own)
        _print_error(exc)
        sys.exit(1)


if __name__ == "__main__":
    main()
