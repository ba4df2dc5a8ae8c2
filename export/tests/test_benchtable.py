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


def test_the_ops_table_compares_each_variant_with_ort_and_the_first(tmp_path, capsys):
    write(tmp_path, "ort", 1, 10.0)
    write(tmp_path, "tract", 1, 15.0)
    write(tmp_path, "tract-ops-none", 1, 20.0)
    write(tmp_path, "tract-ops-all", 1, 15.0)
    variants = [(n, benchtable.load(tmp_path, f"tract-ops-{n}", 1)) for n in ("none", "all")]
    lines = benchtable.ops_table(benchtable.load(tmp_path, "ort", 1), variants)
    assert lines[0].split()[0] == "ops" and lines[0].split()[-2:] == ["/", "none"]
    # pipeline p50: ort 505, none 1010, all 757.5.
    assert lines[1].split()[0] == "none" and lines[1].split()[-2:] == ["2.00", "1.00"]
    assert lines[2].split()[0] == "all" and lines[2].split()[-2:] == ["1.50", "0.75"]
    assert benchtable.main(["benchtable", str(tmp_path), "1", "none", "all"]) == 0
    assert "each alone" in capsys.readouterr().out
    assert benchtable.main(["benchtable", str(tmp_path), "1", "elu"]) == 1
    assert "tract-ops-elu-1.json" in capsys.readouterr().err


def test_the_threads_table_reads_both_engines_at_n_threads(tmp_path, capsys):
    for engine, scale in (("ort", 10.0), ("tract", 15.0), ("ort-t2", 8.0), ("tract-t2", 12.0)):
        write(tmp_path, engine, 1, scale)
    assert benchtable.main(["benchtable", str(tmp_path), "1", "--threads", "2"]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0] + " " + line.split()[1]: line.split() for line in out.splitlines() if line.startswith(("ort ", "tract "))}
    # pipeline p50 of 1..100 x 8 = 404; p99 792.08.
    assert rows["ort 2"][5:] == ["404", "792", "1.96"]
    assert set(rows) == {"ort 1", "ort 2", "tract 1", "tract 2"}
    assert benchtable.main(["benchtable", str(tmp_path), "1", "--threads"]) == 2
    assert benchtable.main(["benchtable", str(tmp_path), "1", "--threads", "3"]) == 1
    assert "ort-t3-1.json" in capsys.readouterr().err


def test_the_flops_are_the_models_products():
    f = benchtable.part_flops()
    # The backbone's five convolutions, multiply-adds counted by hand.
    convs = 42 * 98 * 24 * 3 * 25 + 19 * 47 * 36 * 24 * 25 + 8 * 22 * 48 * 36 * 25 + 6 * 20 * 64 * 48 * 9 + 4 * 18 * 64 * 64 * 9
    assert f["backbone"] == 2 * convs
    # A stage: four layers of qkv, two attention products, output and MLP over 73 tokens, and the head.
    layer = 73 * 64 * 576 + 2 * 3 * 73 * 73 * 64 + 73 * 192 * 64 + 2 * 73 * 64 * 128
    assert f["stage2"] == 2 * (4 * layer + 64 * 64 + 64 * 3)
    assert f["stage1"] == f["stage2"] + 2 * 72 * 64 * 64
    assert f["pipeline"] == f["backbone"] + f["stage1"] + f["stage2"]


def test_the_peak_table_puts_each_part_against_the_peak(tmp_path, capsys):
    write(tmp_path, "ort", 1, 10.0)
    write(tmp_path, "tract", 1, 15.0)
    peak = {"isa": "avx2+fma", "clock_ghz": 2.5, "flops_per_cycle": 32.0, "peak_gflops": 80.0, "achieved_gflops": 79.0}
    (tmp_path / "peak.json").write_text(json.dumps(peak))
    lines = benchtable.peak_table(benchtable.load(tmp_path, "ort", 1), benchtable.load(tmp_path, "tract", 1), peak)
    row = lines[1].split()
    # backbone: 80.5 MFLOP over p50 505 µs (ort) and 757.5 µs (tract).
    flops = benchtable.part_flops()["backbone"]
    assert row[0] == "backbone" and float(row[2]) == pytest.approx(flops / 505 / 1e3, abs=0.05)
    assert float(row[4]) == pytest.approx(flops / 757.5 / 1e3, abs=0.05)
    assert row[5] == f"{100 * flops / 757.5 / 1e3 / 80:.0f}"
    assert "80.0 GFLOP/s" in lines[-1]
    assert benchtable.main(["benchtable", str(tmp_path), "1", "--peak", str(tmp_path / "peak.json")]) == 0
    assert "against the core's peak" in capsys.readouterr().out
    (tmp_path / "bad.json").write_text("{}")
    assert benchtable.main(["benchtable", str(tmp_path), "1", "--peak", str(tmp_path / "bad.json")]) == 2
