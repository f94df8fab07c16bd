"""A CAN log read once into arrays (obu.can.frame_table): every kind of candump line python-can writes comes back
as python-can's own reader reads it, equal payloads are shared, the ID filter counts what it skips, and a bad line
ends the table with the frames before it."""

from __future__ import annotations

from pathlib import Path

import can

from obu.can.frame_table import load_frame_table
from obu.can.replay_bus import ReplayBus

T0 = 1_700_000_000.0


def _write(path: Path, msgs: list[can.Message]) -> Path:
    with can.Logger(str(path)) as writer:
        for m in msgs:
            writer.on_message_received(m)
    return path


def _frames(path: Path) -> list[can.Message]:
    with ReplayBus(path, realtime=False) as bus:
        bus.start()
        out = []
        while (m := bus.recv(0.0)) is not None:
            out.append(m)
        return out


def test_every_kind_of_frame_comes_back_as_logged(tmp_path: Path) -> None:
    msgs = [
        can.Message(timestamp=T0, arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False),
        can.Message(timestamp=T0 + 0.001, arbitration_id=0x18FEF100, data=b"\x03" * 8, is_extended_id=True),
        can.Message(timestamp=T0 + 0.002, arbitration_id=0x124, is_remote_frame=True, dlc=4, is_extended_id=False),
        can.Message(timestamp=T0 + 0.003, arbitration_id=0x125, data=bytes(range(12)), is_fd=True,
                    is_extended_id=False),
        can.Message(timestamp=T0 + 0.004, arbitration_id=0x126, data=b"\x05", is_rx=False, is_extended_id=False),
        can.Message(timestamp=T0 + 0.005, is_error_frame=True),
        can.Message(timestamp=T0 + 0.006, arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False),
    ]
    path = _write(tmp_path / "a.log", msgs)
    got = _frames(path)
    # as python-can's own reader reads the log (its candump writer does not keep a remote frame's DLC)
    kept = [m for m in can.LogReader(str(path)) if not m.is_error_frame]
    assert len(got) == len(kept)
    for want, have in zip(kept, got, strict=True):
        assert (have.arbitration_id, have.is_extended_id, have.is_remote_frame, have.is_fd, have.is_rx) == (
            want.arbitration_id, want.is_extended_id, want.is_remote_frame, want.is_fd, want.is_rx)
        assert bytes(have.data) == bytes(want.data) and have.dlc == want.dlc
        assert abs(have.timestamp - want.timestamp) < 1e-6
        assert isinstance(have.data, bytearray)
    table = load_frame_table(tmp_path / "a.log")
    assert table.data[0] is table.data[-1]  # equal payloads shared
    assert table.error is None


def test_the_id_filter_counts_what_it_skips_and_a_bad_line_ends_the_table(tmp_path: Path) -> None:
    log = tmp_path / "b.log"
    log.write_text("(1700000000.000000) can0 100#0102\n"
                   "(1700000000.010000) can0 200#0304\n"
                   "\n"
                   "(1700000000.020000) can0 100#05\n"
                   "(1700000000.030000) can0 100#0G\n"
                   "(1700000000.040000) can0 100#06\n", encoding="utf-8")
    table = load_frame_table(log, frozenset({0x100}))
    assert list(table.ids) == [0x100, 0x100] and table.filtered == 1
    assert [bytes(d) for d in table.data] == [b"\x01\x02", b"\x05"]
    assert table.error is not None and "b.log:5" in table.error
    assert list(table.t_ns) == [1_700_000_000 * 10**9, 1_700_000_000_020_000_000]


def test_other_formats_go_through_python_cans_reader(tmp_path: Path) -> None:
    msgs = [can.Message(timestamp=T0 + 0.01 * k, arbitration_id=0x100 + k % 2, data=bytes([k]),
                        is_extended_id=False) for k in range(6)]
    table = load_frame_table(_write(tmp_path / "c.asc", msgs), frozenset({0x100}))
    assert [d[0] for d in table.data] == [0, 2, 4] and table.filtered == 3 and table.error is None
