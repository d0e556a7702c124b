"""`safecav compare`: fake run folders with known metrics, the table's closed-form means and
t intervals, grouping, the PNG and its refusal to overwrite, and the errors for bad input."""

import argparse
import csv
import dataclasses
import json
import math

import numpy as np
import pytest
from PIL import Image

from safecav.algo.config import method_config
from safecav.algo.runs import HEADER, read_run
from safecav.config import ConfigError
from safecav.experiments.compare import (
    add_compare_parser,
    compare_main,
    group_curve,
    group_runs,
    write_png,
)

T975_1DOF = 12.706  # two-sided 95% Student t quantile, 1 degree of freedom
CYCLES = 20  # the table averages the last 10%: 2 cycles
STEPS_PER_CYCLE = 16 * 64


def _write_run(folder, method="gt-ca2c", seed=0, cycles=CYCLES, rows=None, **config):
    """A run folder: config.json of the method preset, metrics.csv from `rows(cycle)` ->
    {metric: value or ""} (cells not given are empty)."""
    folder.mkdir(parents=True)
    cfg = method_config(method, scenario="highway", seed=seed, **config)
    (folder / "config.json").write_text(json.dumps(dataclasses.asdict(cfg)))
    with (folder / "metrics.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for c in range(1, cycles + 1):
            cells = rows(c) if rows else {}
            w.writerow([c * STEPS_PER_CYCLE, c, *(cells.get(k, "") for k in HEADER[2:])])
    return folder


def _constant(ret, free, cost, lam, early_return=0.0):
    """Table metrics constant over the last 2 cycles; the return differs before, so that a
    table averaging more than the tail would show it."""

    def rows(c):
        tail = c > CYCLES - 2
        return {
            "charts/return": ret if tail else early_return,
            "charts/collision_free_rate": free,
            "charts/cost_return": cost,
            "charts/lambda": lam,
        }

    return rows


def _compare(argv):
    p = argparse.ArgumentParser(prog="safecav")
    add_compare_parser(p.add_subparsers(dest="command", required=True))
    return compare_main(p.parse_args(["compare", *map(str, argv)]))


def _json(argv, capsys):
    assert _compare([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def _half(a, b):
    """Half width of the 95% t interval of the mean of two values."""
    return T975_1DOF * abs(a - b) / math.sqrt(2) / math.sqrt(2)


@pytest.fixture
def runs(tmp_path):
    a = _write_run(tmp_path / "gt0", seed=0, rows=_constant(100.0, 1.0, 20.0, 0.1))
    b = _write_run(tmp_path / "gt1", seed=1, rows=_constant(200.0, 0.5, 30.0, 0.3))
    c = _write_run(tmp_path / "fc0", method="fc-ca2c", rows=_constant(50.0, 0.8, 10.0, 0.0))
    return a, b, c


def test_json_groups_means_and_intervals(runs, capsys):
    out = _json(runs, capsys)
    gt, fc = out["groups"]
    assert gt["label"] == "highway / gt-ca2c (2 seeds)"
    assert fc["label"] == "highway / fc-ca2c (1 seed)"
    assert gt["seeds"] == [0, 1] and gt["runs"] == [str(runs[0]), str(runs[1])]
    assert gt["steps_reached"] == CYCLES * STEPS_PER_CYCLE and gt["tail_cycles"] == [2, 2]
    ret = gt["metrics"]["charts/return"]
    assert ret["per_seed"] == [100.0, 200.0] and ret["seeds"] == 2
    assert ret["mean"] == pytest.approx(150.0)
    assert ret["lo"] == pytest.approx(150.0 - _half(100, 200))
    assert ret["hi"] == pytest.approx(150.0 + _half(100, 200))
    lam = gt["metrics"]["charts/lambda"]
    assert lam["mean"] == pytest.approx(0.2)
    assert lam["hi"] - lam["lo"] == pytest.approx(2 * _half(0.1, 0.3))
    cost = gt["metrics"]["charts/cost_return"]
    assert (cost["lo"], cost["hi"]) == pytest.approx((25 - _half(20, 30), 25 + _half(20, 30)))
    free = gt["metrics"]["charts/collision_free_rate"]
    # 0.75 +- 3.18 reaches past both ends of [0, 1], where no rate lies
    assert free["mean"] == pytest.approx(0.75) and (free["lo"], free["hi"]) == (0.0, 1.0)
    single = fc["metrics"]["charts/return"]
    assert single["mean"] == pytest.approx(50.0) and single["lo"] is None and single["hi"] is None
    assert out["figure"] is None


def test_empty_cells_are_skipped_in_the_tail(tmp_path, capsys):
    def rows(c):
        # The last cycle finished no episode: its return and rate are empty, not 0
        if c == CYCLES:
            return {"charts/cost_return": 4.0, "charts/lambda": 0.0}
        return {"charts/return": 80.0, "charts/collision_free_rate": 1.0, "charts/lambda": 0.0}

    run = _write_run(tmp_path / "r", rows=rows)
    g = _json([run], capsys)["groups"][0]
    assert g["metrics"]["charts/return"]["mean"] == pytest.approx(80.0)
    # cost return only in the last cycle: the mean of that one cell
    assert g["metrics"]["charts/cost_return"]["mean"] == pytest.approx(4.0)


def test_a_metric_without_values_in_one_runs_tail(tmp_path, capsys):
    a = _write_run(tmp_path / "a", seed=0, rows=_constant(100.0, 1.0, 1.0, 0.0))
    b = _write_run(tmp_path / "b", seed=1, rows=lambda c: {"charts/lambda": 0.0})
    g = _json([a, b], capsys)["groups"][0]
    ret = g["metrics"]["charts/return"]
    assert ret["per_seed"] == [100.0, None] and ret["seeds"] == 1 and ret["lo"] is None
    _compare([a, b])
    assert "100 [1 of 2 seeds]" in capsys.readouterr().out


def test_text_table(runs, capsys):
    assert _compare(runs) == 0
    out = capsys.readouterr().out
    lines = [line for line in out.splitlines() if line.startswith("| highway")]
    assert len(lines) == 2
    gt, fc = lines
    lo, hi = 150 - _half(100, 200), 150 + _half(100, 200)
    assert gt.startswith("| highway / gt-ca2c (2 seeds) | 2 (0, 1) | 20480 |")
    assert f"| 150 ({lo:.0f}-{hi:.0f}) |" in gt and "| 0.750 (0.000-1.000) |" in gt
    assert fc.startswith("| highway / fc-ca2c (1 seed) | 1 (0), no interval | 20480 | 50 |")


def test_groups_are_split_by_what_differs_besides_the_seed(tmp_path):
    short = {"total_steps": 50_000}  # off the preset in every group: tells none apart
    runs = [
        _write_run(tmp_path / "a", seed=0, **short),
        _write_run(tmp_path / "b", seed=1, threads=1, **short),  # speed only: same experiment
        _write_run(tmp_path / "c", seed=0, comm=False, **short),
        _write_run(tmp_path / "d", seed=0, env={"num_ucvs": 3}, **short),
        _write_run(tmp_path / "e", seed=0, total_steps=80_000),
    ]
    groups = group_runs([read_run(r) for r in runs])
    assert [g.label for g in groups] == [
        "highway / gt-ca2c, total_steps=50000 (2 seeds)",
        "highway / gt-ca2c, total_steps=50000, no comm (1 seed)",
        "highway / gt-ca2c, total_steps=50000, env.num_ucvs=3 (1 seed)",
        "highway / gt-ca2c, total_steps=80000 (1 seed)",
    ]
    assert [len(g.runs) for g in groups] == [2, 1, 1, 1]


def test_same_seed_twice_is_refused(tmp_path):
    a = _write_run(tmp_path / "a", seed=2)
    b = _write_run(tmp_path / "b", seed=2)
    with pytest.raises(ConfigError, match="same seed 2"):
        _compare([a, b])
    with pytest.raises(ConfigError, match="given twice"):
        _compare([a, tmp_path / "." / "a"])


def test_curve_skips_empty_cells_and_stops_at_the_shortest_run(tmp_path):
    a = _write_run(
        tmp_path / "a",
        seed=0,
        rows=lambda c: {"charts/return": 100.0} if c % 7 else {},  # empty every 7th cycle
    )
    b = _write_run(
        tmp_path / "b",
        seed=1,
        cycles=CYCLES - 5,
        rows=lambda c: {"charts/return": 200.0} if c > 3 else {},  # no episode at first
    )
    (group,) = group_runs([read_run(a), read_run(b)])
    c = group_curve(group, "charts/return")
    assert c["steps"][-1] == (CYCLES - 5) * STEPS_PER_CYCLE
    assert not np.isnan(c["mean"]).any()
    both = c["seeds"] == 2
    assert c["mean"][both] == pytest.approx(150.0)
    assert c["mean"][~both] == pytest.approx(100.0)  # seed 1 had no value yet there
    assert c["hi"][both] - c["lo"][both] == pytest.approx(2 * _half(100, 200))
    assert np.isnan(c["lo"][~both]).all()


def test_png_is_written_and_not_overwritten(runs, tmp_path, capsys):
    png = tmp_path / "fig" / "curves.png"
    out = _json([*runs, "--out", png, "--metric", "charts/collision_free_rate"], capsys)
    assert out["figure"] == str(png) and out["metric"] == "charts/collision_free_rate"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(png) as im:
        im.verify()
    before = png.read_bytes()
    with pytest.raises(FileExistsError, match="--overwrite"):
        _compare([*runs, "--out", png])
    assert png.read_bytes() == before
    with pytest.raises(FileExistsError):  # a file that appeared after the options were checked
        write_png(png, b"not a png", overwrite=False)
    assert png.read_bytes() == before
    assert _compare([*runs, "--out", png, "--overwrite"]) == 0
    assert png.read_bytes() != before  # another metric: another figure


def test_unknown_metric_lists_the_allowed_ones(runs, tmp_path):
    with pytest.raises(ConfigError, match="charts/retrun") as err:
        _compare([*runs, "--out", tmp_path / "x.png", "--metric", "charts/retrun"])
    assert "charts/return" in str(err.value) and "losses/actor" in str(err.value)
    assert not (tmp_path / "x.png").exists()
    with pytest.raises(ConfigError, match="--metric needs --out"):
        _compare([*runs, "--metric", "charts/lambda"])
    with pytest.raises(ConfigError, match=r"\.png"):
        _compare([*runs, "--out", tmp_path / "x.pdf"])


def test_a_folder_that_is_not_a_run(runs, tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="empty is not a run folder"):
        _compare([runs[0], tmp_path / "empty"])
    with pytest.raises(ConfigError, match="missing is not a run folder"):
        _compare([tmp_path / "missing"])
    cfg = json.loads((runs[1] / "config.json").read_text())
    (runs[1] / "config.json").write_text(json.dumps({**cfg, "seed": -1}))
    with pytest.raises(ConfigError, match=f"{runs[1]}.config.json.*seed"):
        _compare([runs[1]])
    (runs[1] / "config.json").write_text("{")
    with pytest.raises(ConfigError, match="not valid JSON"):
        _compare([runs[1]])
    (runs[0] / "metrics.csv").unlink()
    with pytest.raises(ConfigError, match=f"{runs[0]} has no metrics.csv"):
        _compare([runs[0]])


def _corrupt(run, content):
    if isinstance(content, bytes):
        (run / "metrics.csv").write_bytes(content)
    else:
        (run / "metrics.csv").write_text(content)
    with pytest.raises(ConfigError) as err:
        _compare([run])
    message = str(err.value)
    assert str(run / "metrics.csv") in message and "\n" not in message
    return message


def test_a_metrics_csv_trimmed_to_some_columns_is_read(tmp_path, capsys):
    """benchmarks/results keeps metrics.csv with the columns the figures read: the table
    shows those, and a column out of METRIC_KEYS order is still refused."""
    run = _write_run(tmp_path / "a", rows=_constant(2000.0, 1.0, 12.0, 0.5))
    keep = ["step", "cycle", "charts/return", "charts/lambda"]
    with (run / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    with (run / "metrics.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keep)
        w.writerows([[r[k] for k in keep] for r in rows])
    out = _json([run], capsys)
    metrics = out["groups"][0]["metrics"]
    assert metrics["charts/return"]["mean"] == pytest.approx(2000.0)
    assert metrics["charts/lambda"]["mean"] == pytest.approx(0.5)
    assert metrics["charts/collision_free_rate"]["mean"] is None
    swapped = ["step", "cycle", "charts/lambda", "charts/return"]
    text = ",".join(swapped) + "\n" + "1024,1,0.5,2000\n"
    assert "the columns are in another order" in _corrupt(run, text)


def test_corrupt_metrics_csv(runs):
    run = runs[0]
    header = ",".join(HEADER)
    good = (run / "metrics.csv").read_text().splitlines()[1]
    assert "is empty" in _corrupt(run, "")
    assert "no training cycles" in _corrupt(run, header + "\n")
    wrong = header.replace("charts/lambda", "charts/lamda")
    message = _corrupt(run, wrong + "\n" + good + "\n")
    assert "missing ['charts/lambda']" in message and "unexpected ['charts/lamda']" in message
    cells = good.split(",")
    cells[2] = "abc"  # charts/return
    bad = ",".join(cells)
    message = _corrupt(run, f"{header}\n{good}\n{bad}\n")
    assert "line 3" in message and "charts/return" in message and "'abc'" in message
    assert "2 cells" in _corrupt(run, f"{header}\n1,2\n")
    assert "step must be an integer" in _corrupt(run, f"{header}\n{'x' + good}\n")
    message = _corrupt(run, f"{header}\n{good}\n\n{good}\n")
    assert "line 4" in message and "steps must increase" in message
    assert "not a text file" in _corrupt(run, b"\x89PNG\r\n\x1a\n\xff")


def test_unfinished_last_line_is_left_out_and_reported(tmp_path, capsys):
    run = _write_run(tmp_path / "r", rows=_constant(100.0, 1.0, 1.0, 0.0))
    with (run / "metrics.csv").open("a") as f:
        f.write(f"{(CYCLES + 1) * STEPS_PER_CYCLE},{CYCLES + 1},99")  # cut mid-row
    out = _json([run], capsys)
    assert out["groups"][0]["cycles"] == [CYCLES]
    assert "unfinished" in out["notes"][0]
