"""The price loader: the shipped markets, a user's own files, and every drop / fill / keep rule."""

from __future__ import annotations

import gzip

import numpy as np
import pytest
from conftest import assert_one_line_error

from rl4eng.errors import ConfigError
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
