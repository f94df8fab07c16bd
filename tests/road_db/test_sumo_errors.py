"""The SUMO importer's rejections (each names the file, the line and the element) and its pure helpers."""

from __future__ import annotations

import gzip
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from road_db.errors import RoadDbError
from road_db.formats.sumo import convert_sumo, db_id, import_sumo, sumo_id
from road_db.formats.sumo_roads import green_windows_s


def _sumo_bin() -> Path | None:
    candidates = [Path(sys.executable).parent]
    try:
        import sumo

        candidates.append(Path(sumo.SUMO_HOME) / "bin")
    except ImportError:
        pass
    found = shutil.which("netgenerate")
    if found:
        candidates.append(Path(found).parent)
    return next((c for c in candidates if (c / "netgenerate").exists()), None)


SUMO_BIN = _sumo_bin()
needs_sumo = pytest.mark.skipif(SUMO_BIN is None, reason="SUMO binaries (eclipse-sumo extra) not installed")


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if SUMO_BIN is None:
        pytest.skip("SUMO binaries (eclipse-sumo extra) not installed")
    work = tmp_path_factory.mktemp("sumo_err")
    args = ["--grid", "--grid.number=2", "--grid.length=100", "--tls.guess", "true", "-o", "grid.net.xml"]
    subprocess.run([str(SUMO_BIN / "netgenerate"), *args], cwd=work, check=True, capture_output=True)
    return work / "grid.net.xml"


# -- files that are not SUMO networks ------------------------------------------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(RoadDbError, match=re.escape(f"{tmp_path / 'nope.net.xml'}: no such file")):
        import_sumo(tmp_path / "nope.net.xml")


def test_invalid_xml_names_file_and_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.net.xml"
    bad.write_text('<?xml version="1.0"?>\n<net>\n  <edge id="a">\n</net>\n')
    with pytest.raises(RoadDbError, match=r"bad\.net\.xml: line 4, column \d+: not well-formed XML \(mismatched tag\)"):
        import_sumo(bad)


def test_not_a_sumo_net(tmp_path: Path) -> None:
    routes = tmp_path / "routes.rou.xml"
    routes.write_text('<routes>\n  <route id="r" edges="a b"/>\n</routes>\n')
    with pytest.raises(RoadDbError, match=r"routes\.rou\.xml:1: <routes>: not a SUMO network"):
        import_sumo(routes)


def test_corrupt_gzip(tmp_path: Path) -> None:
    gz = tmp_path / "net.net.xml.gz"
    gz.write_bytes(gzip.compress(b"<net/>")[:12])
    with pytest.raises(RoadDbError, match=r"net\.net\.xml\.gz: corrupt gzip data"):
        import_sumo(gz)


def test_net_without_edges_and_bad_attributes() -> None:
    with pytest.raises(RoadDbError, match=r"x\.net\.xml:1: <net>: the network has no normal edges"):
        convert_sumo(b'<net version="1.20"/>', "x.net.xml")
    bad_shape = (
        b'<net>\n<edge id="e" from="a" to="b">\n'
        b'  <lane id="e_0" index="0" speed="13.9" length="10" shape="0,0 10,zero"/>\n</edge>\n</net>'
    )
    with pytest.raises(RoadDbError, match=r"y\.net\.xml:3: <lane id=\"e_0\">: attribute shape: bad point '10,zero'"):
        convert_sumo(bad_shape, "y.net.xml")


# -- detector files ------------------------------------------------------------------------------------------------


def _detectors(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "det.add.xml"
    p.write_text(f'<?xml version="1.0"?>\n<additional>\n{body}\n</additional>\n')
    return p


@needs_sumo
@pytest.mark.sumo
def test_detector_on_unknown_lane(grid: Path, tmp_path: Path) -> None:
    det = _detectors(tmp_path, '  <inductionLoop id="d1" lane="A0B0_0" pos="5" file="x"/>\n'
                     '  <inductionLoop id="d2" lane="nowhere_0" pos="5" file="x"/>')  # fmt: skip
    with pytest.raises(RoadDbError) as exc:
        import_sumo(grid, det)
    assert str(exc.value) == f"{det}:4: <inductionLoop id=\"d2\">: unknown lane 'nowhere_0' (not in the network)"


@needs_sumo
@pytest.mark.sumo
def test_detector_on_internal_lane(grid: Path, tmp_path: Path) -> None:
    det = _detectors(tmp_path, '  <e1Detector id="j" lane=":A0_0_0" pos="1" file="x"/>')
    with pytest.raises(RoadDbError, match=r"det\.add\.xml:3: <e1Detector id=\"j\">: lane ':A0_0_0' is not in the road"):
        import_sumo(grid, det)


@needs_sumo
@pytest.mark.sumo
def test_detector_beyond_its_lane(grid: Path, tmp_path: Path) -> None:
    det = _detectors(tmp_path, '  <instantInductionLoop id="far" lane="A0B0_0" pos="500" file="x"/>')
    with pytest.raises(RoadDbError, match=r":3: <instantInductionLoop id=\"far\">: pos=500.0 .* friendlyPos"):
        import_sumo(grid, det)
    det = _detectors(tmp_path, '  <inductionLoop id="neg" lane="A0B0_0" pos="-500" file="x"/>')
    with pytest.raises(RoadDbError, match=r"<inductionLoop id=\"neg\">: pos=-500.0"):
        import_sumo(grid, det)


@needs_sumo
@pytest.mark.sumo
def test_detector_file_errors(grid: Path, tmp_path: Path) -> None:
    det = _detectors(tmp_path, '  <inductionLoop id="d" lane="A0B0_0" file="x"/>')
    with pytest.raises(
        RoadDbError, match=r"det\.add\.xml:3: <inductionLoop id=\"d\">: missing required attribute 'pos'"
    ):
        import_sumo(grid, det)
    det = _detectors(tmp_path, '  <inductionLoop id="d" lane="A0B0_0" pos="1" file="x"/>\n'
                     '  <inductionLoop id="d" lane="A0B0_0" pos="9" file="x"/>')  # fmt: skip
    with pytest.raises(RoadDbError, match=r":4: <inductionLoop id=\"d\">: duplicate detector ID 'd'"):
        import_sumo(grid, det)
    with pytest.raises(RoadDbError, match=r"grid\.net\.xml:\d+: <net>: not a SUMO additional file"):
        import_sumo(grid, grid)  # the net itself is no detector file


# -- pure helpers --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("sumo", "ours"),
    [("A0B1", "A0B1"), ("-1234#2", "-1234%232"), ("a/b c", "a%2Fb%20c"), ("50%", "50%25"), (":J_0_1", ":J_0_1")],
)
def test_db_id_examples(sumo: str, ours: str) -> None:
    assert db_id(sumo) == ours
    assert sumo_id(ours) == sumo


@given(st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=255), min_size=1, max_size=20))
def test_db_id_round_trips_and_is_a_valid_id(ident: str) -> None:
    out = db_id(ident)
    assert sumo_id(out) == ident
    assert re.fullmatch(r"[^/*$#?\s]+", out)


def test_green_windows() -> None:
    phases = ((30.0, "Gr"), (5.0, "yr"), (20.0, "rG"), (5.0, "ry"), (10.0, "Gr"))
    # link 0: green in phases 0 and 4, which wrap around the cycle end into one 40 s window
    assert green_windows_s(phases, 0) == [(60.0, 100.0)]
    assert green_windows_s(phases, 1) == [(35.0, 55.0)]
    assert green_windows_s(((10.0, "G"), (10.0, "g")), 0) == [(0.0, 20.0)]  # always green
    assert green_windows_s(((10.0, "G"), (5.0, "r"), (20.0, "G"), (5.0, "r")), 0) == [(0.0, 10.0), (15.0, 35.0)]
    assert green_windows_s(((10.0, "r"),), 0) == []


# -- absurd lane geometry --------------------------------------------------------------------------------------------


def _one_lane_net(shape: str) -> bytes:
    return (
        '<net>\n<edge id="e" from="a" to="b">\n'
        f'  <lane id="e_0" index="0" speed="13.9" length="10" shape="{shape}"/>\n</edge>\n'
        '<junction id="a" type="dead_end" x="0" y="0"/>\n<junction id="b" type="dead_end" x="10" y="0"/>\n</net>'
    ).encode()


@pytest.mark.parametrize("shape", ["0,-1.6 1e9,-1.6", "0,-1.6 inf,-1.6", "0,-1.6 10,nan", "-1e8,0 10,0"])
def test_lane_shape_not_finite_or_beyond_the_coordinate_limit(shape: str) -> None:
    with pytest.raises(RoadDbError, match=r"z\.net\.xml:3: <lane id=\"e_0\">: lane shape point .* is not finite or is "
                                          r"beyond 1e\+08 m"):
        convert_sumo(_one_lane_net(shape), "z.net.xml")


def test_very_long_lane_imports_with_bounded_offset_samples() -> None:
    """A 90 000 km lane (inside the coordinate limit) imports quickly: the offset sampling is capped."""
    db = convert_sumo(_one_lane_net("0,-1.6 9e7,-1.6"), "long.net.xml")
    (section,) = [s for s in db.sections if s.id == "e"]
    assert section.lanes[0].centre_offset_m == pytest.approx(0.0)


def test_mean_offset_sample_count_is_capped(monkeypatch: pytest.MonkeyPatch) -> None:
    import numpy as np

    from road_db.formats import sumo_roads

    seen: list[int] = []
    real = sumo_roads.geom.points_at

    def spy(line: Any, s: Any) -> Any:
        seen.append(len(s))
        return real(line, s)

    monkeypatch.setattr(sumo_roads.geom, "points_at", spy)
    ref = np.array([[0.0, 0.0], [5e7, 0.0]])
    lane = np.array([[0.0, -1.6], [5e7, -1.6]])
    assert sumo_roads.mean_offset_m(ref, lane) == pytest.approx(-1.6)
    assert 0 < seen[-1] <= 5000
    assert sumo_roads.mean_offset_m(ref / 1e6, lane / np.array([1e6, 1.0])) == pytest.approx(-1.6)
    assert seen[-1] == 51  # 50 m lane: one sample per metre, as before


def test_a_normal_lane_of_zero_length_is_still_an_error() -> None:
    """Only internal (junction) lanes may be degenerate: a road lane without length is a broken network."""
    with pytest.raises(RoadDbError, match=r"z\.net\.xml:3: <lane id=\"e_0\">: lane shape has zero length"):
        convert_sumo(_one_lane_net("5,-1.6 5,-1.6"), "z.net.xml")
