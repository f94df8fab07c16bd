"""Two OBU daemons started with one vehicle ID: both flag ``id_conflict`` (their positions interleave under one key)."""

from __future__ import annotations

import time

import zenoh

from tests.conftest import free_tcp_port
from tests.obu.test_daemon import client_config, start, start_router
from tests.processes import Proc, heartbeats


def test_two_obus_with_one_vehicle_id_both_flag_it_and_a_third_vehicle_does_not() -> None:
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {"CVIS_OBU_ID_CHECK_S": "0.2"}
    router = start_router(endpoint)
    procs: list[Proc] = []
    try:
        for vehicle_id in ("car7", "car7", "car8"):  # live virtual buses nobody sends on: reports from the clock
            procs.append(start(["obu", "run", "--vehicle-id", vehicle_id, "--connect", endpoint, "--can-interface",
                                "virtual", "--can-channel", f"silent_{port}_{len(procs)}"],
                               f"obu {vehicle_id} running", env=env))
        with zenoh.open(client_config(endpoint)) as session:
            deadline = time.monotonic() + 20
            while not (len(beats := heartbeats(session, "obu", "car7")) == 2
                       and all("id_conflict" in hb.flags for _, hb in beats)):
                assert time.monotonic() < deadline, beats
                time.sleep(0.2)
            assert all(hb.counters["id_conflict_replies"] >= 1 for _, hb in beats)
            for proc in procs[:2]:
                proc.wait_for("another daemon answers as obu 'car7'")
            (_, other), = heartbeats(session, "obu", "car8")
            assert "id_conflict" not in other.flags and other.counters["id_conflict_replies"] == 0
    finally:
        for proc in procs:
            proc.stop()
        router.stop()
    assert not any("another daemon answers" in line for line in procs[2].lines)
