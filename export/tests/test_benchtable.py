"""The bench table: rounds pooled per engine, percentiles and the ratio."""

import json

import pytest
from statedrive_export import benchtable


def write(work, engine, rnd, scale):
    samples = {p: [scale * (i + 1) for i in range(100)] for p in benchtable.COMPARED}
    if engine == "tract":
        samples |= {p: [float(i) for i in range(100)] for p in benchtable.TRACT_ONLY}
    (work / f"{engine}-{rnd}.json").write_text(json.dumps({"samples": samples}))


def test_rounds_are_pooled_and_the_ratio_is_of_the_medians(tmp_path):
    for r in (1, 2):
        write(tmp_path, "ort", r, 10.0)
        write(tmp_path, "tract", r, 15.0)
    ort, tract = benchtable.load(tmp_path, "ort", 2), benchtable.load(tmp_path, "tract", 2)
    assert len(ort["backbone"]) == 200
    lines = benchtable.table(ort, tract)
    assert lines[0].split() == ["part", "ort", "p50", "ort", "p99", "tract", "p50", "tract", "p99", "tract/ort", "p50"]
    row = lines[1].split()
    # 1..100 times 10: p50 505, p99 990.1; tract 15 times: 757.5 and 1485.15.
    assert row[0] == "backbone"
    assert row[1:6] == ["505", "990", "758", "1485", "1.50"]
    assert lines[5].split() == ["preprocess", "50", "98"]
    assert lines[-1].startswith("(microseconds")


def test_a_missing_or_broken_round_names_its_file(tmp_path, capsys):
    write(tmp_path, "ort", 1, 10.0)
    (tmp_path / "tract-1.json").write_text("{}")
    with pytest.raises(ValueError, match="tract-1.json"):
        benchtable.load(tmp_path, "tract", 1)
    assert benchtable.main(["benchtable", str(tmp_path), "1"]) == 1
    assert "tract-1.json" in capsys.readouterr().err
    assert benchtable.main(["benchtable"]) == 2
