"""``cvis roaddb ...``: argument parsing only (the work is in the package's modules)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from road_db.models import RoadDatabase

_PLOT_SUFFIXES = (".png", ".svg", ".pdf")
"""What `roaddb plot --output` writes (matplotlib picks the format by the name)."""

app = typer.Typer(no_args_is_help=True, help="The onboard lane geometry database.")

FileArg = Annotated[Path, typer.Argument(help="road database JSON file", show_default=False)]


@app.command("schema")
def schema() -> None:
    """Print the JSON Schema of the database file format."""
    typer.echo(json.dumps(RoadDatabase.model_json_schema(), indent=2))


@app.command("validate")
def validate_cmd(file: FileArg) -> None:
    """List every problem of a database file, schema violations included (exit 1 if any; exit 2 if it cannot be
    read or is not a JSON object)."""
    from road_db.errors import RoadDbError
    from road_db.formats.json import load_road_db
    from road_db.index import RoadIndex
    from road_db.summary import headline
    from road_db.validate import validate

    try:
        db = load_road_db(file)
    except RoadDbError as exc:
        if not exc.field_paths:  # unreadable, not UTF-8, not JSON, not an object: exit 2 (cvis.cli.run)
            raise
        typer.echo(str(exc))  # one line per schema violation, "FILE: field.path: message"
        typer.echo(f"{file}: {len(exc.field_paths)} problem(s)", err=True)
        raise typer.Exit(1) from None
    problems = validate(db)
    for problem in problems:
        typer.echo(str(problem))
    if problems:
        typer.echo(f"{file}: {len(problems)} problem(s)", err=True)
        raise typer.Exit(1)
    typer.echo(f"ok: {headline(RoadIndex.build(db))}")


@app.command("show")
def show(file: FileArg) -> None:
    """Print a summary: sections, lane drops, stop lines, intersections, signal plans, loops, RSUs."""
    from rich.console import Console

    from road_db.formats.json import load_road_db
    from road_db.index import RoadIndex
    from road_db.summary import summary
    from road_db.validate import validate

    db = load_road_db(file)
    problems = validate(db)
    Console(width=160).print(summary(RoadIndex.build(db), problems))


def _parse_bbox(text: str) -> tuple[float, float, float, float]:
    parts = text.split(",")
    try:
        x0, y0, x1, y1 = (float(p) for p in parts)
    except ValueError:
        raise typer.BadParameter(f"expected X_MIN,Y_MIN,X_MAX,Y_MAX in metres, got {text!r}") from None
    return x0, y0, x1, y1


@app.command("plot")
def plot(
    file: FileArg,
    output: Annotated[Path, typer.Option("--output", "-o", help="image file to write (.png, .svg, .pdf)")],
    bbox: Annotated[str | None, typer.Option("--bbox", help="area X_MIN,Y_MIN,X_MAX,Y_MAX in metres")] = None,
    around: Annotated[str | None, typer.Option("--around", help="zoom on this intersection or RSU ID")] = None,
    radius_m: Annotated[float, typer.Option("--radius", help="half-size of the --around area, metres")] = 60.0,
    labels: Annotated[bool, typer.Option("--labels/--no-labels", help="draw section and RSU labels")] = True,
    dpi: Annotated[int, typer.Option("--dpi", min=30, max=600)] = 150,
) -> None:
    """Draw sections, lanes, lane drops, connections, stop lines, loops and RSUs to an image file."""
    from road_db.formats.json import load_road_db
    from road_db.index import RoadIndex

    if output.is_dir():
        raise ValueError(f"--output {output}: is a directory (give a file name, e.g. {output / 'roads.png'})")
    if output.suffix.lower() not in _PLOT_SUFFIXES:
        raise ValueError(f"--output {output}: give a file name ending in {', '.join(_PLOT_SUFFIXES)} "
                         "(the format comes from it)")
    index = RoadIndex.build(load_road_db(file))
    area = None if bbox is None else _parse_bbox(bbox)
    if around is not None:
        centres = {i.id: i.position for i in index.db.intersections if i.position is not None}
        centres.update({r.id: r.position for r in index.db.rsus})
        if around not in centres:
            raise ValueError(f"--around {around!r}: no intersection with a position or RSU with that ID "
                             f"(have: {', '.join(sorted(centres))})")
        cx, cy = centres[around]
        area = (cx - radius_m, cy - radius_m, cx + radius_m, cy + radius_m)
    from road_db.plot import save_plot

    width_px, height_px = save_plot(index, output, bbox=area, labels=labels, dpi=dpi)
    typer.echo(f"wrote {output} ({width_px} x {height_px} px)")


@app.command("import-sumo")
def import_sumo_cmd(
    net: Annotated[Path, typer.Argument(help="SUMO network, .net.xml or .net.xml.gz", show_default=False)],
    output: Annotated[Path, typer.Option("--output", "-o", help="road database JSON file to write")],
    loops: Annotated[
        Path | None,
        typer.Option("--loops", help="SUMO additional file with inductionLoop / e1Detector / instantInductionLoop"),
    ] = None,
    name: Annotated[str | None, typer.Option("--name", help="database name (default: the network file's stem)")] = None,
) -> None:
    """Import a SUMO network (and its induction loops): SUMO's edge and lane IDs, SUMO's coordinates.

    Writes the database, then lists any validation problem (exit 1 if there is one; exit 2 if an input is bad).
    """
    from road_db.formats.json import save_road_db
    from road_db.formats.sumo import import_sumo
    from road_db.index import RoadIndex
    from road_db.summary import headline
    from road_db.validate import validate

    db = import_sumo(net, loops, name=name)
    problems = validate(db)
    save_road_db(db, output)
    for problem in problems:
        typer.echo(str(problem))
    if problems:
        typer.echo(f"{output}: written, but with {len(problems)} problem(s)", err=True)
        raise typer.Exit(1)
    typer.echo(f"wrote {output}: {headline(RoadIndex.build(db))}")
