"""The one table format (granmri_core/formats/tables.py): spec-driven writer and reader."""

from __future__ import annotations

import json

import numpy as np
import pytest

from granmri_core.errors import FileFormatError, InputError
from granmri_core.formats import tables
from granmri_core.formats.tables import Column

SPEC = (
    Column("position_mm", "position", 1e3, "mm", "centre"),
    Column("n", "n", kind="int", description="count"),
    Column("extra_mm2_per_s2", "extra", 1e6, "mm^2/s^2", optional=True),
    Column("flag", "flag", kind="flag", description="flags"),
)


def _data(extra=None):
    return {"position": np.array([1e-4, 2.5e-4, 4e-4]), "n": np.array([1, 2, 3]),
            "extra": extra, "flag": np.array(["ok", "a;b", "ok"])}


def test_write_read_round_trip(tmp_path):
    path = tmp_path / "t.csv"
    settings = {"arr": np.arange(2), "x": np.float64(np.nan), "i": np.int64(3), "p": tmp_path}
    assert tables.write_table(path, SPEC, _data(np.array([1e-6, np.nan, 2e-6])), settings) == path
    text = path.read_text().splitlines()
    assert text[0] == "position_mm,n,extra_mm2_per_s2,flag"
    assert text[2] == "0.25,2,nan,a;b"
    table, side = tables.read_table(path, SPEC)
    assert side == {"arr": [0, 1], "x": "nan", "i": 3, "p": str(tmp_path)}  # strict JSON
    json.loads((tmp_path / "t.csv.json").read_text(), parse_constant=pytest.fail)
    assert table["n"].dtype == np.int64 and table["flag"].tolist() == ["ok", "a;b", "ok"]
    si = tables.to_si(table, SPEC)
    np.testing.assert_allclose(si["position"], _data()["position"], rtol=1e-15)
    np.testing.assert_allclose(si["extra"], [1e-6, np.nan, 2e-6], rtol=1e-15)


def test_optional_column_left_out_and_rows_kept(tmp_path):
    path = tables.write_table(tmp_path / "t.csv", SPEC, _data(), {},
                              keep=np.array([True, False, True]), float_format="%.3g")
    assert path.read_text().splitlines() == ["position_mm,n,flag", "0.1,1,ok", "0.4,3,ok"]
    table, _ = tables.read_table(path, SPEC)
    assert "extra_mm2_per_s2" not in table.columns


def test_legacy_flag_separator_is_read(tmp_path):
    path = tmp_path / "old.csv"
    path.write_text("position_mm,n,flag\n0.1,1,single|zero_variance\n0.2,2,ok\n")
    table, settings = tables.read_table(path, SPEC)
    assert table["flag"].tolist() == ["single;zero_variance", "ok"] and settings == {}
    assert tables.split_flags("a|b; c") == ["a", "b", "c"]
    assert tables.join_flags([]) == "ok" and tables.join_flags(["a", "b"]) == "a;b"


@pytest.mark.parametrize("text, field, expected, line", [
    ("position_mm,n,flag\n0.1,1,ok\nabc,2,ok\n", "position_mm", "finite numbers", 3),
    ("position_mm,n,flag\n0.1,1,ok\ninf,2,ok\n", "position_mm", "finite numbers", 3),
    ("position_mm,n,flag\n0.1,1.5,ok\n", "n", "integers", 2),
    ("position_mm,n,flag\n0.1,,ok\n", "n", "integers", 2),
    ("position_mm,flag\n0.1,ok\n", "columns", "columns ['n']", None),
    ("position_mm,n,flag\n0.1,1,ok,9\n", "file", "one value per header column", None),
    ("", "file", "a CSV table", None),
])
def test_reader_names_file_column_and_line(tmp_path, text, field, expected, line):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(FileFormatError, match=field) as info:
        tables.read_table(path, SPEC)
    assert info.value.field == field and expected in info.value.expected
    assert info.value.source == (f"{path}:{line}" if line else str(path))


def test_sidecar_and_missing_file_errors(tmp_path):
    with pytest.raises(FileFormatError, match="not found"):
        tables.read_table(tmp_path / "none.csv", SPEC)
    path = tables.write_table(tmp_path / "t.csv", SPEC, _data(), {})
    (tmp_path / "t.csv.json").write_text("[1, 2]")
    with pytest.raises(FileFormatError, match="sidecar"):
        tables.read_table(path, SPEC)
    with pytest.raises(InputError, match="existing directory"):
        tables.write_table(tmp_path / "no" / "t.csv", SPEC, _data(), {})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv", "t.csv.json"]
    with pytest.raises(InputError, match="kind"):
        Column("x", "x", kind="string")


def test_text_columns_round_trip_as_str(tmp_path):
    spec = (Column("name", "name", kind="text"), Column("x_mm", "x", 1e3, "mm"))
    data = {"name": np.array(["d060_U41_mu05", "12", "a b"]), "x": np.array([1e-3, 2e-3, 3e-3])}
    path = tables.write_table(tmp_path / "t.csv", spec, data, {})
    table, _ = tables.read_table(path, spec)
    assert list(table["name"]) == ["d060_U41_mu05", "12", "a b"]
    assert all(isinstance(v, str) for v in table["name"])


def test_profile_and_dem_tables_share_the_format(tmp_path):
    from conftest import scene_signal

    from granmri_core.dem.average import CSV_COLUMNS as DEM_COLUMNS
    from granmri_core.processing.process import process
    from granmri_core.processing.profile import CSV_COLUMNS, read_profile_csv

    path = process(scene_signal(n_voxel=6, n_p=24)).to_csv(tmp_path / "p.csv")
    table, settings = read_profile_csv(path)
    names = [c.name for c in CSV_COLUMNS if c.name in table.columns]
    assert list(table.columns) == names and settings == json.loads(
        (tmp_path / "p.csv.json").read_text())
    for spec in (CSV_COLUMNS, DEM_COLUMNS):
        assert [c.name for c in spec if c.kind == "flag"] == ["flag"]
        assert all(c.factor == 1e3 for c in spec if c.name.endswith(("_mm", "_mm_per_s")))
        assert all(c.factor == 1e6 for c in spec if c.name.endswith("_mm2_per_s2"))
