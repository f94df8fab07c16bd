"""The SUMO co-simulation world of ``cvis loadtest --sumo CONFIG.sumocfg`` (wiring only: the co-simulation is
:mod:`sim.sumo_cosim`).

Traffic, signals and induction loops come from SUMO; each equipped vehicle's SUMO trajectory becomes its CAN log
through the sim's ECU emulation, the loops' passages become actuations, the truth is SUMO's, and the road database
is imported from the configuration's network (with its loops). ``--vehicles`` caps the number of vehicles with an
OBU (the others are traffic); the scenario options of the simulated world (``--headway-s``, ``--lanes``,
``--streams``, ``--road-db``) do not apply. ``--sumo example`` builds and uses the bundled example
(``sim/data/sumo_example``).
"""

from __future__ import annotations

from pathlib import Path

from cvis.loadtest import LoadTestConfig, PreparedWorld, WorldWriter

__all__ = ["EXAMPLE", "sumo_world"]

EXAMPLE = "example"
"""``--sumo example``: the bundled example scenario, built with netconvert into the run's work directory."""


def sumo_world(sumocfg: Path | str) -> WorldWriter:
    """A world writer running SUMO on ``sumocfg`` (or :data:`EXAMPLE`). ``ValueError`` (``SumoCosimError``) when
    SUMO is missing or the configuration is invalid, naming the file."""

    def write(cfg: LoadTestConfig, run_dir: Path) -> PreparedWorld:
        from road_db.formats.json import load_road_db
        from sim.ecu import REALISTIC
        from sim.sumo_cosim import build_example, write_sumo_run

        config = Path(sumocfg).resolve()  # the user's working directory, whatever directory SUMO runs in
        if str(sumocfg) == EXAMPLE:
            config = build_example(cfg.work_dir.resolve() / "sumo_example")
        sensors = REALISTIC if cfg.can_rate_hz == 50.0 else REALISTIC.model_copy(
            update={"name": f"realistic_{cfg.can_rate_hz:g}hz", "rate_hz": cfg.can_rate_hz})
        run = write_sumo_run(config, run_dir, duration_s=cfg.duration_s, seed=cfg.seed, max_vehicles=cfg.vehicles,
                             sensors=sensors)
        sumo = run.summary.get("sumo", {})
        reasons: dict[str, int] = dict(sumo.get("traffic_reasons", {}))
        n_vehicles = int(sumo.get("vehicles", len(run.vehicle_ids) + len(run.traffic)))
        why = "; ".join(f"{n} {reason}" for reason, n in sorted(reasons.items(), key=lambda kv: -kv[1]))
        text = (f"SUMO {config.name}: {n_vehicles} vehicles departed within {cfg.duration_s:g} s, "
                f"{len(run.vehicle_ids)} with an OBU, {len(run.traffic)} traffic" + (f" ({why})" if why else ""))
        teleported = int(sumo.get("teleported", 0))
        if teleported:
            text += f"; {teleported} teleported (their traces end there)"
        return PreparedWorld(
            run.run_dir, run.road_db, text,
            {"sumo_config": str(config), "road_db_name": load_road_db(run.road_db).name,
             "groups": {"sumo_traffic": reasons}, "sumo_vehicles": n_vehicles,
             "road_db_problems": list(run.problems)},
            vehicles=n_vehicles, equipped=len(run.vehicle_ids))

    return write
