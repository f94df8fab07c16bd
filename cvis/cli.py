"""The ``cvis`` command: one typer app that mounts each package's commands.

Argument parsing only; the work is in the packages. A :class:`cvis.errors.CliError` (or a ``ValueError`` from
validating user input in a command) becomes ``error: <message>`` on stderr and a non-zero exit; click's usage
errors (an unknown option or command, a missing or bad value) become ``error: <command>: <message>``, exit 2.
"""

from __future__ import annotations

import difflib
import logging
import sys
from typing import Annotated

import typer

from cvis.errors import CliError, describe_validation_error
from cvis.net import DEFAULT_ROUTER_ENDPOINT, ZenohSettings
from cvis.termination import Terminated, terminated

app = typer.Typer(
    name="cvis",
    help="Lane-level positioning without GPS: RSU and OBU services over Eclipse Zenoh.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


_mounted = False


def _mount() -> None:
    global _mounted
    if _mounted:
        return
    _mounted = True
    from road_db.cli import app as roaddb_app

    app.add_typer(roaddb_app, name="roaddb", help="The onboard lane geometry database: validate, show, plot, import.")
    from obu.cli import app as obu_app

    app.add_typer(obu_app, name="obu", help="The onboard unit: replay a drive offline, run the daemon.")
    from rsu.cli import app as rsu_app

    app.add_typer(rsu_app, name="rsu", help="The roadside unit: replay detector files, run the daemon.")
    from sim.cli import app as sim_app

    app.add_typer(sim_app, name="sim", help="The vehicle simulator with ground truth: CAN frames, loop actuations.")
    from cvis.watch import app as watch_app

    app.add_typer(watch_app, name="watch", help="Subscribe to the position and calibration streams, live.")
    from cvis.eval_cli import app as eval_app

    app.add_typer(eval_app, name="eval", help="Evaluation: the paper's experiments, and a real drive.")
    from cvis.loadtest_cli import loadtest

    app.command("loadtest", help="Multi-vehicle load test of calibration on loopback.")(loadtest)
    from cvis.status import status

    app.command("status")(status)
    from cvis.demo import demo

    app.command("demo")(demo)


@app.callback()
def _root(
    verbose: Annotated[int, typer.Option("--verbose", "-v", count=True, help="-v info, -vv debug logs")] = 0,
) -> None:
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)


@app.command("router")
def router(
    listen: Annotated[list[str] | None, typer.Option("--listen", "-l", help="endpoint to listen on")] = None,
    connect: Annotated[list[str] | None, typer.Option("--connect", "-e", help="another router to connect to")] = None,
    config: Annotated[str | None, typer.Option("--config", help="optional JSON5 zenoh config file")] = None,
) -> None:
    """Run a Zenoh router in-process until SIGINT/SIGTERM."""
    from cvis.router import run_router

    settings = ZenohSettings(
        mode="router",
        listen=listen or [DEFAULT_ROUTER_ENDPOINT],
        connect=connect or [],
        config_file=config,
    )

    def ready(zid: str) -> None:
        typer.echo(f"router {zid} listening on {', '.join(settings.listen)}", err=True)

    raise typer.Exit(run_router(settings, on_ready=ready))


def run(typer_app: typer.Typer, argv: list[str] | None = None, prog_name: str | None = None) -> int:
    """Run a typer app, turning user errors into ``error: <message>`` and an exit code."""
    try:
        rc = typer_app(args=argv, prog_name=prog_name, standalone_mode=False)
        if terminated():  # SIGTERM, taken as an exception where a command asked for it (cvis.termination)
            return 143
    except CliError as exc:
        typer.echo(f"error: {exc}", err=True)
        return exc.exit_code
    except ConnectionError as exc:  # the network cannot be joined or a port is taken: not bad input
        typer.echo(f"error: {exc}", err=True)
        return 1
    except (ValueError, OSError) as exc:
        typer.echo(f"error: {describe_validation_error(exc)}", err=True)
        return 2
    except typer.Exit as exc:
        return 143 if terminated() else int(exc.exit_code or 0)
    except Terminated:
        return 143
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        # click's own errors (typer vendors click, so match by shape, not by class).
        show = getattr(exc, "show", None)
        exit_code = getattr(exc, "exit_code", None)
        if callable(show) and isinstance(exit_code, int):
            if type(exc).__name__ == "NoArgsIsHelpError":  # a group without its command: its help
                show()
                return exit_code
            typer.echo(f"error: {_usage_error_text(exc, _command_path(typer_app, argv, prog_name))}", err=True)
            return 2 if exit_code == 2 else exit_code
        if type(exc).__name__ == "Abort":
            return 143 if terminated() else 130
        raise
    return rc if isinstance(rc, int) else 0


def _command_path(typer_app: typer.Typer, argv: list[str] | None, prog_name: str | None) -> str:
    """The command ``argv`` names (``cvis sim run``): for the click errors raised without a context."""
    cmd = typer.main.get_command(typer_app)
    words = [prog_name or cmd.name or "cvis"]
    for token in sys.argv[1:] if argv is None else argv:
        commands = getattr(cmd, "commands", None)
        if not isinstance(commands, dict):
            break
        if token.startswith("-"):  # the root's own options (-v) take no value
            continue
        if token not in commands:
            break
        words.append(token)
        cmd = commands[token]
    return " ".join(words)


def _usage_error_text(exc: Exception, fallback: str) -> str:
    """``<command>: <click's message>`` on one line; a "Possible options" list only of names close to the one
    typed (click's own list can be unrelated: ``--bogus`` -> ``--out``)."""
    ctx = getattr(exc, "ctx", None)
    command = getattr(ctx, "command_path", None) or fallback
    possibilities = getattr(exc, "possibilities", None)
    option = getattr(exc, "option_name", None)
    if possibilities and isinstance(option, str):
        close = [p for p in possibilities if _similar(option, p)]
        exc.possibilities = close  # type: ignore[attr-defined]
    format_message = getattr(exc, "format_message", None)
    message = str(format_message()) if callable(format_message) else str(exc)
    return f"{command}: {' '.join(message.split())}"


def _similar(typed: str, name: str) -> bool:
    """Whether option ``name`` is a plausible correction of ``typed`` (a typo or a prefix, dashes aside)."""
    a, b = typed.lstrip("-").lower(), name.lstrip("-").lower()
    return bool(a) and (b.startswith(a) or a.startswith(b) or difflib.SequenceMatcher(None, a, b).ratio() >= 0.75)


def main(argv: list[str] | None = None) -> int:
    """Console-script entry point (mounting imports every command's module: a Ctrl-C then exits 130 too)."""
    try:
        _mount()
    except KeyboardInterrupt:
        return 130
    return run(app, argv, prog_name="cvis")


if __name__ == "__main__":
    sys.exit(main())
