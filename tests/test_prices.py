"""The price loader: the shipped markets, a user's own files, and every drop / fill / keep rule."""

from __future__ import annotations

import gzip
import hashlib
import math
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error

from rl4eng.errors import ConfigError
from rl4eng.plants.battery_market import prices as prices_module
from rl4eng.plants.battery_market.prices import (
    DATA_DIR,
    REGIONS,
    load_prices_csv,
    load_region,
    read_prices,
)

STANDARD = "Datetime (UTC),Datetime (Local),Price (USD/MWh)"


def hourly(n: int, *, start_day: str = "2024-01-08", price=lambda i: 50.0 + i) -> list[str]:
    """``n`` plain rows ``timestamp,price`` (UTC, with offset) from ``start_day`` 00:00."""
    base = np.datetime64(f"{start_day}T00:00")
    return [f"{(base + np.timedelta64(i, 'h')).astype(str)}+00:00,{price(i)}" for i in range(n)]


def write(tmp_path, lines: list[str], name: str = "prices.csv"):
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


# ------------------------------------------------------------------ the shipped data
@pytest.mark.parametrize("region", REGIONS)
def test_shipped_region_is_five_contiguous_years_as_upstream(region):
    series = load_region(region)
    assert len(series) == 43_848  # 2020-2024: 3 x 8760 + 2 x 8784 hours, none missing
    assert series.filled_hours == 0 and series.dropped_duplicates == 0
    assert series.first_hour.isoformat() == "2020-01-01T00:00:00+00:00"
    assert series.hour_utc(len(series) - 1).isoformat() == "2024-12-31T23:00:00+00:00"
    # the rows are upstream's: the first one, read back from the shipped gzip file
    with gzip.open(DATA_DIR / f"{region}.csv.gz", "rt") as f:
        assert f.readline().strip() == STANDARD
        first = f.readline().strip().split(",")
    assert series.prices[0] == pytest.approx(float(first[2]) / 1000)
    assert (DATA_DIR / "LICENSE").read_text().startswith("MIT License")


def test_shipped_local_calendar_follows_daylight_saving():
    series = load_region("DE-LU")
    offsets = set(series.utc_offset_minutes.tolist())
    assert offsets == {60, 120}  # CET and CEST
    dates = series.local_dates
    # 2024-03-31 (clocks forward) has 23 local hours, 2024-10-27 (back) 25, others 24
    for day, hours in (("2024-03-31", 23), ("2024-10-27", 25), ("2024-06-12", 24)):
        assert int((dates == np.datetime64(day)).sum()) == hours
    spring = series.local_hour[dates == np.datetime64("2024-03-31")]
    assert 2 not in spring.tolist()  # the skipped hour: kept as real time, the clock jumps
    assert (series.prices < 0).sum() > 0  # negative prices kept


def test_unknown_region_names_the_choices():
    with pytest.raises(ConfigError, match="ES") as info:
        load_region("FR")
    assert "prices_csv" in str(info.value)


# ------------------------------------------------------------------ formats
def test_standardized_file_reads_like_the_shipped_one(tmp_path):
    rows = [STANDARD] + [
        f"2024-01-08 {h:02d}:00:00+00:00,2024-01-08 {h + 1:02d}:00:00+01:00,{40 + h}"
        for h in range(20)
    ]
    series = load_prices_csv(write(tmp_path, rows))
    assert len(series) == 20
    np.testing.assert_allclose(series.prices, (40 + np.arange(20)) / 1000)
    assert series.local_hour.tolist() == list(range(1, 21))
    assert series.utc_offset_minutes.tolist() == [60] * 20


def test_plain_two_columns_with_and_without_header(tmp_path):
    with_header = load_prices_csv(write(tmp_path, ["time,price", *hourly(30)], "a.csv"))
    without = load_prices_csv(write(tmp_path, hourly(30), "b.csv"))
    np.testing.assert_array_equal(with_header.prices, without.prices)
    assert with_header.prices[0] == pytest.approx(0.050)  # per MWh by default
    assert with_header.weekday[0] == 0  # 2024-01-08 was a Monday


def test_plain_file_with_local_offsets_and_semicolons(tmp_path):
    rows = [f"2024-01-08T{h:02d}:00+01:00;{30 + h}" for h in range(24)]
    series = load_prices_csv(write(tmp_path, ["zeit;preis", *rows]))
    assert series.first_hour.isoformat() == "2024-01-07T23:00:00+00:00"
    assert series.local_hour.tolist() == list(range(24))


def test_a_header_naming_kwh_reads_prices_per_kwh(tmp_path):
    series = load_prices_csv(
        write(tmp_path, ["time,price ($/kWh)", *hourly(24, price=lambda i: 0.1)])
    )
    np.testing.assert_allclose(series.prices, 0.1)


def test_gzip_file_is_read(tmp_path):
    path = tmp_path / "p.csv.gz"
    path.write_bytes(gzip.compress(("\n".join(hourly(24)) + "\n").encode()))
    assert len(load_prices_csv(path)) == 24


# ------------------------------------------------------------------ the rules
def test_rows_out_of_order_are_sorted(tmp_path):
    rows = hourly(24)
    series = load_prices_csv(write(tmp_path, rows[12:] + rows[:12]))
    np.testing.assert_allclose(series.prices, (50 + np.arange(24)) / 1000)


def test_blank_lines_are_dropped(tmp_path):
    rows = hourly(24)
    assert len(load_prices_csv(write(tmp_path, [*rows[:5], "", "  ", *rows[5:]]))) == 24


def test_short_gap_of_missing_hours_is_filled_by_interpolation(tmp_path):
    rows = hourly(24, price=lambda i: 10.0 * i)
    series = load_prices_csv(write(tmp_path, rows[:5] + rows[8:]))  # hours 5, 6, 7 missing
    assert len(series) == 24 and series.filled_hours == 3
    np.testing.assert_allclose(series.prices, 10.0 * np.arange(24) / 1000)


def test_long_gap_is_an_error_naming_file_line_and_fix(tmp_path):
    rows = hourly(24)
    path = write(tmp_path, rows[:5] + rows[9:])  # 4 hours missing
    with pytest.raises(ConfigError) as info:
        load_prices_csv(path)
    message = str(info.value)
    assert str(path) in message and "line 6" in message and "4 hours are missing" in message
    assert "\n" not in message


@pytest.mark.parametrize("cell", ["", "nan", "NA", "null"])
def test_empty_price_cells_are_filled(tmp_path, cell):
    rows = hourly(24, price=lambda i: 10.0 * i)
    rows[7] = rows[7].rsplit(",", 1)[0] + "," + cell
    series = load_prices_csv(write(tmp_path, rows))
    assert series.filled_hours == 1 and series.prices[7] == pytest.approx(0.070)


def test_many_empty_cells_are_an_error(tmp_path):
    rows = hourly(24)
    for i in range(6, 10):
        rows[i] = rows[i].rsplit(",", 1)[0] + ","
    with pytest.raises(ConfigError, match=r"line 7: 4 consecutive hours have no price"):
        load_prices_csv(write(tmp_path, rows))


def test_empty_prices_at_the_ends_are_dropped(tmp_path):
    rows = hourly(24)
    rows[0] = rows[0].rsplit(",", 1)[0] + ","
    rows[-1] = rows[-1].rsplit(",", 1)[0] + ","
    series = load_prices_csv(write(tmp_path, rows))
    assert len(series) == 22 and series.first_hour.hour == 1


def test_repeated_hour_with_the_same_price_is_dropped(tmp_path):
    rows = hourly(24)
    series = load_prices_csv(write(tmp_path, rows[:10] + [rows[9]] + rows[10:]))
    assert len(series) == 24 and series.dropped_duplicates == 1


def test_repeated_hour_with_another_price_is_an_error(tmp_path):
    rows = hourly(24)
    clash = rows[9].rsplit(",", 1)[0] + ",999"
    with pytest.raises(ConfigError, match=r"line 11: .*given again \(first on line 10\)"):
        load_prices_csv(write(tmp_path, rows[:10] + [clash] + rows[10:]))


def _naive_local_day(day: str, clock: list[int]) -> list[str]:
    return [f"{day} {h:02d}:00,{40 + h}" for h in clock]


def test_naive_23_hour_day_is_a_daylight_saving_error(tmp_path):
    # 2024-03-31, a Sunday: local clocks jump from 02:00 to 03:00
    rows = _naive_local_day("2024-03-30", list(range(24))) + _naive_local_day(
        "2024-03-31", [h for h in range(24) if h != 2]
    )
    with pytest.raises(ConfigError, match="daylight saving") as info:
        load_prices_csv(write(tmp_path, rows))
    assert "23 hours" in str(info.value) and "UTC offset" in str(info.value)


def test_naive_25_hour_day_is_a_daylight_saving_error(tmp_path):
    # 2024-10-27, a Sunday: local clocks go back from 03:00 to 02:00
    rows = _naive_local_day("2024-10-27", [0, 1, 2, 2, *range(3, 24)])
    with pytest.raises(ConfigError, match="daylight saving") as info:
        load_prices_csv(write(tmp_path, rows))
    assert "25 hours" in str(info.value)


def test_daylight_saving_days_with_offsets_are_kept(tmp_path):
    # The same 23-hour day written with offsets: real time is contiguous, the clock skips 02:00.
    rows = [f"2024-03-31T{h:02d}:00+01:00,{40 + h}" for h in (0, 1)] + [
        f"2024-03-31T{h:02d}:00+02:00,{40 + h}" for h in range(3, 24)
    ]
    series = load_prices_csv(write(tmp_path, rows))
    assert len(series) == 23 and series.filled_hours == 0
    assert series.local_hour.tolist() == [0, 1, *range(3, 24)]


@pytest.mark.parametrize(("cell", "named"), [("abc", "'abc' is not a number"), ("€45", "€45")])
def test_non_numeric_price_is_an_error(tmp_path, cell, named):
    rows = hourly(24)
    rows[4] = rows[4].rsplit(",", 1)[0] + "," + cell
    with pytest.raises(ConfigError, match="line 5") as info:
        load_prices_csv(write(tmp_path, rows))
    assert named in str(info.value)


def test_decimal_comma_in_a_comma_file_is_an_error_with_the_fix(tmp_path):
    rows = hourly(24)
    rows[3] = rows[3].rsplit(",", 1)[0] + ",45,3"
    with pytest.raises(ConfigError, match="line 4: 3 cells") as info:
        load_prices_csv(write(tmp_path, rows))
    assert "45.3" in str(info.value)


def test_not_a_timestamp_and_not_on_the_hour_are_errors(tmp_path):
    rows = hourly(24)
    with pytest.raises(ConfigError, match="line 3: 'yesterday' is not a timestamp"):
        load_prices_csv(write(tmp_path, rows[:2] + ["yesterday,4"] + rows[3:], "a.csv"))
    with pytest.raises(ConfigError, match="not on the hour"):
        load_prices_csv(write(tmp_path, [*rows, "2024-01-09T00:15+00:00,4"], "b.csv"))


def test_a_bad_timestamp_in_the_first_row_is_named_not_taken_for_a_header(tmp_path):
    rows = hourly(24)
    for name, first in (("a.csv", "2020-13-01,45"), ("b.csv", "2020-13-01 00:00,")):
        with pytest.raises(ConfigError, match="line 1: '2020-13-01") as info:
            load_prices_csv(write(tmp_path, [first, *rows], name))
        assert "is not a timestamp" in str(info.value)
    # A header is still a header: its price cell is text.
    assert len(load_prices_csv(write(tmp_path, ["when,price", *rows], "c.csv"))) == 24


def test_timestamps_with_and_without_offsets_in_one_file_are_an_error(tmp_path):
    # The file: naive and +01:00 alternating, which read as hours 0, 2, 2, 4, 4, ...
    rows = [
        f"2024-01-08T{h:02d}:00,{50 + h}" if h % 2 == 0 else f"2024-01-08T{h:02d}:00+01:00,{50 + h}"
        for h in range(1, 24)
    ]
    with pytest.raises(
        ConfigError, match="line 3: 2024-01-08T02:00 has no UTC offset, line 2 has one"
    ) as info:
        load_prices_csv(write(tmp_path, ["time,price", *rows]))
    assert "mixed" in str(info.value)
    standard = [STANDARD, "2024-01-01 00:00:00,2024-01-01 01:00:00+01:00,61.1"]
    standard.append("2024-01-01 01:00:00+00:00,2024-01-01 02:00:00+01:00,62.1")
    with pytest.raises(ConfigError, match="line 3: .* has a UTC offset, line 2 has none"):
        load_prices_csv(write(tmp_path, standard, "s.csv"))


def test_a_directory_is_named_as_one(tmp_path):
    with pytest.raises(ConfigError, match=f"{tmp_path} is a directory") as info:
        load_prices_csv(tmp_path)
    assert "does not exist" not in str(info.value)


# ------------------------------------------------------------------ outliers
@pytest.mark.parametrize("region", REGIONS)
def test_every_shipped_region_passes_the_outlier_rule_unchanged(region):
    series = load_region(region)  # the default price_outliers=error: an outlier would raise
    assert series.clipped_outliers == 0
    mwh = series.prices * 1000
    median = np.median(mwh)
    mad = max(np.median(np.abs(mwh - median)), prices_module.MIN_OUTLIER_MAD * 1000)
    deviation = np.abs(mwh - median).max() / mad
    # The rule's margin over the real spikes and negative prices of the data (72 MAD at most).
    assert 10 < deviation < prices_module.OUTLIER_MADS / 10


@pytest.mark.parametrize(
    ("cell", "shown"), [("1e9", "1e+09"), ("1e300", "1e+300"), ("-1e9", "-1e+09")]
)
def test_an_outlier_is_an_error_naming_the_row_and_the_value(tmp_path, cell, shown):
    rows = hourly(48, price=lambda i: 50.0 + 20 * np.sin(i / 4))
    rows[30] = rows[30].rsplit(",", 1)[0] + f",{cell}"
    with pytest.raises(
        ConfigError, match=f"line 31: the price {re.escape(shown)} per MWh is an outlier"
    ) as info:
        load_prices_csv(write(tmp_path, rows))
    assert "price_outliers=clip" in str(info.value) and "price_outliers=keep" in str(info.value)


def test_real_spikes_and_negative_prices_pass_the_outlier_rule(tmp_path):
    # A calm file (median 50, MAD about 10 $/MWh) with a price-cap spike and a price floor.
    rows = hourly(72, price=lambda i: 50.0 + 15 * np.sin(i / 4))
    rows[10] = rows[10].rsplit(",", 1)[0] + ",4000"  # the European day-ahead cap (EUR/MWh)
    rows[20] = rows[20].rsplit(",", 1)[0] + ",-500"  # its floor
    series = load_prices_csv(write(tmp_path, rows))
    assert series.prices[10] == pytest.approx(4.0) and series.prices[20] == pytest.approx(-0.5)


def test_price_outliers_clip_clips_to_the_bound_and_keep_keeps(tmp_path):
    rows = hourly(48, price=lambda i: 50.0 + 20 * np.sin(i / 4))
    rows[30] = rows[30].rsplit(",", 1)[0] + ",1e9"
    rows[31] = ""  # an empty hour next to it is filled from the clipped price, not from 1e9
    path = write(tmp_path, rows)
    raw = np.array([50.0 + 20 * np.sin(i / 4) for i in range(48) if i not in (30, 31)])
    with_outlier = np.append(raw, 1e9)  # the median and MAD are the file's, the outlier's too
    median = np.median(with_outlier)
    mad = np.median(np.abs(with_outlier - median))
    bound = (median + prices_module.OUTLIER_MADS * mad) / 1000
    clipped = load_prices_csv(path, price_outliers="clip")
    assert clipped.clipped_outliers == 1
    assert clipped.prices[30] == pytest.approx(bound)
    assert clipped.prices[31] < bound
    kept = load_prices_csv(path, price_outliers="keep")
    assert kept.clipped_outliers == 0 and kept.prices[30] == pytest.approx(1e6)
    with pytest.raises(ConfigError, match="price_outliers='drop' is invalid"):
        load_prices_csv(path, price_outliers="drop")


def test_a_file_carries_the_sha256_of_its_bytes(tmp_path):
    path = write(tmp_path, hourly(24))
    assert load_prices_csv(path).sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    gz = tmp_path / "p.csv.gz"
    gz.write_bytes(gzip.compress(path.read_bytes()))
    assert load_prices_csv(gz).sha256 == hashlib.sha256(gz.read_bytes()).hexdigest()


@pytest.mark.parametrize(
    ("header", "price", "hint"),
    [
        ("time,price ($/kWh)", 60.0, "USD/MWh"),  # $/MWh labelled as $/kWh: thousands per kWh
        ("time,price", 0.06, "$/kWh"),  # $/kWh read as $/MWh
    ],
)
def test_a_unit_plainly_off_is_an_error(tmp_path, header, price, hint):
    rows = [header, *hourly(24, price=lambda i: price)]
    with pytest.raises(ConfigError, match="unit is plainly off") as info:
        load_prices_csv(write(tmp_path, rows))
    assert hint in str(info.value)


def test_missing_file_and_wrong_columns(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_prices_csv(tmp_path / "nope.csv")
    with pytest.raises(ConfigError, match="4 columns"):
        read_prices("a,b,c,d\n1,2,3,4\n", source="x.csv")


# ------------------------------------------------------------------ the plant on a user's file
def test_env_reads_a_users_file_and_splits_by_its_dates(tmp_path):
    from rl4eng.plants.battery_market import BatteryMarketEnv

    rows = hourly(24 * 40, start_day="2024-01-01", price=lambda i: 50 + 30 * np.sin(i / 3.0))
    path = write(tmp_path, rows)
    dates = {
        "train_dates": ["2024-01-01", "2024-01-20"],
        "validation_dates": ["2024-01-21", "2024-01-30"],
        "test_dates": ["2024-01-31", "2024-02-06"],
    }
    env = BatteryMarketEnv(prices_csv=str(path), days=2, split="test", batch_size=4, **dates)
    assert env.starts.numel() > 0
    first = env.series.local_dates[env.starts.numpy()]
    assert (first >= np.datetime64("2024-01-31")).all()
    env.rollout(env.max_steps)
    with pytest.raises(ValueError, match="split='test' has no 7-day episode"):
        BatteryMarketEnv(prices_csv=str(path), split="test", **dates)


def test_bad_user_file_is_a_one_line_command_error(tmp_path, run_main, capsys):
    from rl4eng import evaluate as ev_cli

    rows = hourly(24)
    rows[4] = rows[4].rsplit(",", 1)[0] + ",abc"
    path = write(tmp_path, rows)
    out = tmp_path / "run"
    status = run_main(
        ev_cli.main,
        "rl4eng.evaluate",
        ["env=battery_market", f"env.prices_csv={path}", f"hydra.run.dir={out}"],
    )
    assert status == 2
    assert_one_line_error(capsys.readouterr().err, "prices_csv", str(path), "line 5")
    assert not (out / "results.json").exists()


def test_prices_csv_with_another_region_is_a_conflict(tmp_path):
    from rl4eng.plants.battery_market import BatteryMarketEnv

    path = write(tmp_path, hourly(24 * 40, start_day="2024-01-01"))
    with pytest.raises(ConfigError, match=f"prices_csv={path} and region=ES name two sources"):
        BatteryMarketEnv(prices_csv=str(path), region="ES", days=2, **SMALL_DATES)
    assert BatteryMarketEnv(prices_csv=str(path), days=2, **SMALL_DATES).market == str(path)


def test_prices_sha256_pins_the_file_a_run_read(tmp_path):
    from rl4eng.plants.battery_market import BatteryMarketEnv

    path = write(tmp_path, hourly(24 * 40, start_day="2024-01-01"))
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    env = BatteryMarketEnv(prices_csv=str(path), days=2, **SMALL_DATES)
    assert env.params["prices_sha256"] == env.prices_sha256 == digest
    assert env.split_copy("validation").prices_sha256 == digest  # a copy reads the same bytes
    pinned = BatteryMarketEnv(prices_csv=str(path), prices_sha256=digest, days=2, **SMALL_DATES)
    assert pinned.prices_sha256 == digest
    path.write_text(path.read_text().replace(",50.0\n", ",51.0\n", 1))  # one price edited
    with pytest.raises(ConfigError, match=f"{path} has changed: its sha256 is now") as info:
        BatteryMarketEnv(prices_csv=str(path), prices_sha256=digest, days=2, **SMALL_DATES)
    assert f"prices_sha256={digest} was recorded" in str(info.value)
    assert BatteryMarketEnv(region="ES").prices_sha256 is None  # shipped: the version pins it
    with pytest.raises(ConfigError, match="no prices_csv is given"):
        BatteryMarketEnv(prices_sha256=digest)


def test_price_outliers_is_an_env_parameter_in_the_schema_and_help(tmp_path, run_main, capsys):
    from rl4eng import train as train_cli
    from rl4eng.plants.battery_market import BatteryMarketEnv

    rows = hourly(24 * 40, start_day="2024-01-01", price=lambda i: 50 + 30 * np.sin(i / 3.0))
    rows[100] = rows[100].rsplit(",", 1)[0] + ",1e9"
    path = write(tmp_path, rows)
    with pytest.raises(ConfigError, match="line 101: the price 1e\\+09 per MWh is an outlier"):
        BatteryMarketEnv(prices_csv=str(path), days=2, **SMALL_DATES)
    env = BatteryMarketEnv(prices_csv=str(path), price_outliers="clip", days=2, **SMALL_DATES)
    assert env.series.clipped_outliers == 1 and env.series.prices.max() < 1e3  # not 1e6
    assert run_main(train_cli.main, "rl4eng.train", ["env=battery_market", "--help"]) in (0, None)
    out = capsys.readouterr().out
    assert "  env.price_outliers: str = error\n      what is done with an outlier" in out
    assert "env.prices_sha256: str | None = null" in out


# ------------------------------------------------------------------ what a run records and judges
#: the splits of a 46-day file from 2024-01-01 (2-day episodes): small enough for a quick run.
SMALL_DATES = {
    "train_dates": ["2024-01-01", "2024-01-24"],
    "validation_dates": ["2024-01-25", "2024-02-03"],
    "test_dates": ["2024-02-04", "2024-02-14"],
}
SMALL_ENV = [
    "env=battery_market",
    "env.days=2",
    *(f"env.{k}=['{a}','{b}']" for k, (a, b) in SMALL_DATES.items()),
]
QUICK = ["eval.episodes=4", "periodic_eval_episodes=2", "eval.plots=false", "progress=false"]


def market_file(tmp_path, name: str = "prices.csv"):
    """46 days of hourly prices from 2024-01-01 (a daily cycle, 20-80 $/MWh)."""
    rows = hourly(24 * 46, start_day="2024-01-01", price=lambda i: 50 + 30 * np.sin(i / 3.82))
    return write(tmp_path, rows, name)


def strict_json(path):
    """``path``'s JSON read by a strict parser: NaN, Infinity and -Infinity are refused."""
    import json

    def refuse(token):
        raise ValueError(f"{path} is not strict JSON: {token}")

    return json.loads(path.read_text(), parse_constant=refuse)


@pytest.mark.slow
def test_a_run_records_its_files_hash_resume_refuses_and_evaluate_names_a_change(
    tmp_path, in_process_cli, monkeypatch
):
    from rl4eng.run import run as run_module
    from rl4eng.run.checkpoint import CHECKPOINT_NAME

    path = market_file(tmp_path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    run = tmp_path / "run"
    first: list[bytes] = []
    save = run_module.save_checkpoint

    def keep_first(target, payload):
        save(target, payload)
        if not first:
            first.append(Path(target).read_bytes())

    monkeypatch.setattr(run_module, "save_checkpoint", keep_first)
    args = [*SMALL_ENV, f"env.prices_csv={path}", "algo=dqn", *QUICK]
    frames = ["algo.total_frames=2048", "algo.eval_interval=1024"]
    code, _, err = in_process_cli("train", [*args, *frames, f"hydra.run.dir={run}"])
    assert code == 0, err
    monkeypatch.setattr(run_module, "save_checkpoint", save)
    results = strict_json(run / "results.json")
    assert results["env_params"]["prices_sha256"] == digest
    assert results["eval_env_params"]["prices_sha256"] == digest
    # The run as a kill after its first checkpoint leaves it: resumable.
    (run / CHECKPOINT_NAME).write_bytes(first[0])
    (run / "results.json").unlink()
    before = sorted((str(p), p.read_bytes()) for p in run.rglob("*") if p.is_file())

    path.write_text(path.read_text().replace(",50.0\n", ",500.0\n", 1))  # one price edited
    edited = hashlib.sha256(path.read_bytes()).hexdigest()
    code, _, err = in_process_cli("train", [f"resume={run}"])
    assert code == 2
    assert_one_line_error(err, f"{path} has changed", edited, f"prices_sha256={digest}")
    assert sorted((str(p), p.read_bytes()) for p in run.rglob("*") if p.is_file()) == before

    judged = tmp_path / "judged"
    code, out, err = in_process_cli(
        "evaluate",
        [f"checkpoint={run}", "eval.episodes=4", "eval.plots=false", f"hydra.run.dir={judged}"],
    )
    assert code == 0, err
    assert strict_json(judged / "results.json")["env_changed"] == {
        "prices_sha256": [digest, edited]
    }
    assert "The plant differs from training: prices_sha256" in out

    # The case: the file's run judged "on ES" judged the file again.
    spain = tmp_path / "spain"
    code, _, err = in_process_cli(
        "evaluate", [f"checkpoint={run}", "env.region=ES", f"hydra.run.dir={spain}"]
    )
    assert code == 2
    assert_one_line_error(err, f"prices_csv={path} and region=ES", "env.prices_csv=null")
    assert not spain.exists()
    code, _, err = in_process_cli(
        "train", [*args, "env.region=ES", f"hydra.run.dir={tmp_path / 'fresh'}"]
    )
    assert code == 2
    assert_one_line_error(err, f"prices_csv={path} and region=ES")
    assert not (tmp_path / "fresh").exists()


@pytest.mark.slow
def test_results_json_is_strict_json_when_kept_outliers_make_nan(tmp_path, in_process_cli):
    rows = market_file(tmp_path).read_text().splitlines()
    rows[100] = rows[100].rsplit(",", 1)[0] + ",1e300"  # a training-split hour
    path = write(tmp_path, rows, "spiked.csv")
    out = tmp_path / "ev"
    args = [*SMALL_ENV, f"env.prices_csv={path}", "eval.episodes=4", f"hydra.run.dir={out}"]
    code, _, err = in_process_cli("evaluate", args)
    assert code == 2
    assert_one_line_error(err, "line 101: the price 1e+300 per MWh is an outlier")
    code, _, err = in_process_cli("evaluate", [*args, "env.price_outliers=keep"])
    assert code == 0, err
    results = strict_json(out / "results.json")
    # The NaN: the ridge forecast fitted on a training split holding 1e300.
    assert results["non_finite"]["policies.mpc_forecast.metrics.forecast_mae"] == "NaN"
    assert results["policies"]["mpc_forecast"]["metrics"]["forecast_mae"] is None
    assert results["env_params"]["prices_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()


def test_write_json_writes_non_finite_values_as_null_and_says_where(tmp_path):
    import torch

    from rl4eng.io import write_json

    data = {"a": 1.5, "b": {"c": [1.0, math.nan, -math.inf]}, "t": torch.tensor([math.inf])}
    written = strict_json(write_json(tmp_path / "r.json", data))
    assert written == {
        "a": 1.5,
        "b": {"c": [1.0, None, None]},
        "t": [None],
        "non_finite": {"b.c[]": "-Infinity, NaN", "t[]": "Infinity"},
    }
    assert "non_finite" not in strict_json(write_json(tmp_path / "ok.json", {"a": 1.0}))
