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


_GOOD = [b"(1700000000.000000) can0 100#0102\n", b"(1700000000.010000) can0 100#03\n",
         b"(1700000000.020000) can0 101#R\n", b"(1700000000.030000) can0 100#04\n"]


def _spoiled(path: Path) -> Path:
    """Good lines around a garbage line, a line with bytes that are not UTF-8, and times beyond int64 ns (fast path
    and python-can's path, a remote frame)."""
    path.write_bytes(_GOOD[0] + b"hello there\n" + _GOOD[1] + b"(1700000000.015000) can0 100#\xff\xfe\n"
                     + b"(99999999999.000000) can0 100#05\n" + _GOOD[2] + b"(99999999999.5) can0 101#R\n" + _GOOD[3])
    return path


def test_skip_bad_lines_counts_every_kind_of_bad_line_and_keeps_the_frames_after_them(tmp_path: Path) -> None:
    path = _spoiled(tmp_path / "s.log")
    table = load_frame_table(path, skip_bad_lines=True)
    assert list(table.ids) == [0x100, 0x100, 0x101, 0x100]
    assert [bytes(d) for d in table.data] == [b"\x01\x02", b"\x03", b"", b"\x04"]
    assert table.bad_lines == 4 and table.error is None
    assert [e.split(": not a candump frame")[0] for e in table.bad_line_examples] == [
        f"{path}:2", f"{path}:4", f"{path}:5", f"{path}:7"]
    assert "hello there" in table.bad_line_examples[0] and "int64" in table.bad_line_examples[2]


def test_without_skipping_a_bad_byte_or_a_huge_time_ends_the_table_keeping_the_frames_before(tmp_path: Path) -> None:
    for bad in (b"(1700000000.015000) can0 100#\xff\xfe\n", b"(99999999999.000000) can0 100#05\n",
                b"(99999999999.5) can0 101#R\n"):
        path = tmp_path / "t.log"
        path.write_bytes(_GOOD[0] + _GOOD[1] + bad + _GOOD[3])
        table = load_frame_table(path)  # never raises, whatever the line
        assert list(table.ids) == [0x100, 0x100], bad
        assert table.error is not None and f"{path}:3: not a candump frame" in table.error, table.error
