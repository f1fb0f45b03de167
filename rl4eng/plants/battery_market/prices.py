"""Hourly electricity prices: the shipped day-ahead markets and a user's own CSV file.

Two file formats are read (a ``.gz`` file is decompressed first):

* the **standardized** format of the shipped data, three columns::

      Datetime (UTC),Datetime (Local),Price (USD/MWh)
      2024-01-01 00:00:00+00:00,2024-01-01 01:00:00+01:00,61.1129644

* a **plain two-column** file, ``timestamp,price``, with or without a header row. A timestamp
  with a UTC offset (``2024-01-01T01:00+01:00``, ``...Z``) gives both the instant and the local
  clock; a timestamp without one is read as UTC, and its clock is also the calendar the plant
  observes. Every timestamp of a file is written the same way: all with offsets, or all without.

Prices are per MWh unless the price column's header names kWh (``price ($/kWh)``,
``EUR per kWh``); the plant works in $/kWh (currency units per kWh: no currency is converted).
The separator may be ``,``, ``;`` or a tab.

What is done with what real files contain (each rule has a test in ``tests/test_prices.py``):

==========================================  ======  =============================================
what                                        rule    how
==========================================  ======  =============================================
blank lines                                 drop    skipped
rows out of time order                      keep    sorted by their instant
negative prices                             keep    as they are (charging then earns money)
local days of 23 or 25 hours (daylight      keep    with UTC offsets the series is continuous in
saving), timestamps with offsets                    real time; the local clock skips or repeats
                                                    an hour, as the calendar features do
the same in timestamps *without* offsets    error   a 23-hour day looks like a missing hour and a
                                                    25-hour day like a duplicated one: write the
                                                    timestamps with their offsets, or in UTC
an hour given twice with the same price     drop    the repeat is dropped
an hour given twice with two prices         error   which one is right cannot be known
empty price (``""``, ``nan``, ``NA``,       fill    linear interpolation between the neighbouring
``null``) or missing rows, at most                  hours, if the gap is at most
``max_fill_hours`` (3) consecutive hours            ``max_fill_hours`` long
a longer gap                                error   fill it in the file, or cut the file there
empty prices at the start or end of file    drop    the series starts or ends at the first or
                                                    last priced hour
a price that is not a number (``"abc"``,    error   names the line and the text
``"45,3"``, ``"€45"``), or infinite
a timestamp that is not on the hour         error   the plant steps hourly: aggregate first
a bad timestamp in the first row            error   names the line: a header's price cell is
(``2020-13-01,45``)                                 text, so a first row whose price is a number
                                                    (or whose first cell starts with a digit) is
                                                    data, never taken for a header
timestamps with and without offsets in one  error   which clock the naive ones are on cannot be
file                                                known: write them all one way
a price far from the file's others          error   an *outlier*: ``|price - median| > 1000 *
(``1e9``, ``1e300``)                        (or     max(MAD, 0.01 $/kWh)`` (median and median
                                            clip,   absolute deviation over the file's prices);
                                            keep)   ``price_outliers=clip`` clips it to that bound,
                                                    ``keep`` keeps it (see :data:`OUTLIER_MADS`)
a median price above 2 $/kWh or below       error   plainly the wrong unit (prices of thousands
0.001 $/kWh (after the unit conversion)             per kWh, or $/kWh read as $/MWh): label the
                                                    price column with its unit
==========================================  ======  =============================================

Every error is one :class:`~rl4eng.errors.ConfigError` line naming the file, the line and the fix.
A series read from a file carries the SHA-256 of the file's bytes (:attr:`PriceSeries.sha256`), so
a run can record which data it read.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as dt
import functools
import gzip
import hashlib
import io
import math
import re
from pathlib import Path

import numpy as np

from rl4eng.errors import ConfigError

__all__ = [
    "DATA_DIR",
    "OUTLIER_MADS",
    "PRICE_OUTLIERS",
    "REGIONS",
    "PriceSeries",
    "load_prices_csv",
    "load_region",
    "read_prices",
]

#: where the shipped markets live (``<REGION>.csv.gz``, with their LICENSE and README).
DATA_DIR = Path(__file__).resolve().parents[2] / "data" / "day_ahead_prices"
#: the shipped markets: Germany-Luxembourg (ENTSO-E), Spain (OMIE), California (CAISO).
REGIONS = ("DE-LU", "ES", "US-CAL-CISO")
#: consecutive hours without a price that are filled by linear interpolation (more: an error).
MAX_FILL_HOURS = 3
#: plausible median |price| in $/kWh after the unit conversion (outside: the unit is wrong).
PLAUSIBLE_MEDIAN = (0.001, 2.0)
#: a price further than this many median absolute deviations (MAD) from the file's median is an
#: outlier. Real markets stay well inside it: the shipped files' largest deviation is 72 MADs
#: (California's 1,201 $/MWh of 2022 against a median of 45 and a MAD of 16 $/MWh, 2020-2024),
#: their negative prices (-484 $/MWh in Germany, 2023) 12; a cell of 1e9 $/MWh is 2e7.
OUTLIER_MADS = 1000.0
#: the smallest MAD the outlier rule uses ($/kWh): a file of (nearly) constant prices still
#: allows deviations of 1000 * 0.01 = 10 $/kWh (10,000 $/MWh).
MIN_OUTLIER_MAD = 0.01
#: what is done with an outlier: ``error`` (one line naming the row), ``clip`` (to the rule's
#: bound, median +- OUTLIER_MADS * MAD) or ``keep``.
PRICE_OUTLIERS = ("error", "clip", "keep")
#: price cells read as "no price" (compared lower-case).
_EMPTY = {"", "nan", "na", "n/a", "null", "none"}
_UNIT = re.compile(r"(?:/|\bper\b)\s*([km])wh", re.IGNORECASE)
_EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)


@dataclasses.dataclass(frozen=True, eq=False)
class PriceSeries:
    """An hourly price series, contiguous in real (UTC) time.

    Attributes:
        source: where it came from (a file path, or ``"shipped DE-LU"``).
        first_hour: the UTC instant of the first price (timezone-aware).
        prices: price of each hour in $/kWh (float64, ``(hours,)``); hour ``i`` starts at
            ``first_hour + i`` hours.
        utc_offset_minutes: the local clock's offset from UTC in each hour (int, ``(hours,)``).
        filled_hours: hours without a price in the file, filled by interpolation.
        dropped_duplicates: rows dropped because they repeated an hour with the same price.
        clipped_outliers: outliers clipped to the rule's bound (``price_outliers="clip"``).
        sha256: the SHA-256 (hex) of the file's bytes as stored (``""``: parsed from text).
    """

    source: str
    first_hour: dt.datetime
    prices: np.ndarray
    utc_offset_minutes: np.ndarray
    filled_hours: int = 0
    dropped_duplicates: int = 0
    clipped_outliers: int = 0
    sha256: str = ""

    def __len__(self) -> int:
        return int(self.prices.shape[0])

    @functools.cached_property
    def _local(self) -> np.ndarray:
        start = np.datetime64(self.first_hour.replace(tzinfo=None), "m")
        hours = np.arange(len(self), dtype=np.int64) * 60
        return start + (hours + self.utc_offset_minutes).astype("timedelta64[m]")

    @property
    def local_dates(self) -> np.ndarray:
        """The local calendar date of each hour (``datetime64[D]``)."""
        return self._local.astype("datetime64[D]")

    @property
    def local_hour(self) -> np.ndarray:
        """The local clock's hour of each hour, 0..23 (int64)."""
        minutes = (self._local - self._local.astype("datetime64[D]")).astype(np.int64)
        return minutes // 60

    @property
    def weekday(self) -> np.ndarray:
        """The local weekday of each hour, 0 = Monday .. 6 = Sunday (int64)."""
        # 1970-01-01 was a Thursday (weekday 3).
        return (self.local_dates.astype(np.int64) + 3) % 7

    @property
    def month(self) -> np.ndarray:
        """The local month of each hour, 1..12 (int64)."""
        return self._local.astype("datetime64[M]").astype(np.int64) % 12 + 1

    def hour_utc(self, index: int) -> dt.datetime:
        """The UTC instant at which hour ``index`` of the series starts."""
        return self.first_hour + dt.timedelta(hours=int(index))


# ---------------------------------------------------------------------------------- the shipped data
def load_region(region: str) -> PriceSeries:
    """The shipped day-ahead prices of ``region`` (one of :data:`REGIONS`), 2020-2024."""
    if region not in REGIONS:
        raise ConfigError(
            f"region={region!r} is not shipped: choose one of {', '.join(REGIONS)}, or give your "
            "own file with prices_csv=PATH"
        )
    path = DATA_DIR / f"{region}.csv.gz"
    return _cached_read(str(path), *_stamp(path), source=f"shipped {region}")


def load_prices_csv(
    path: str | Path,
    *,
    max_fill_hours: int = MAX_FILL_HOURS,
    price_outliers: str = "error",
) -> PriceSeries:
    """A user's own hourly prices (see the module docstring for the formats and the rules).

    Args:
        path: the CSV file (``.gz``: compressed).
        max_fill_hours: the longest run of missing hours filled by interpolation.
        price_outliers: what to do with an outlier (:data:`PRICE_OUTLIERS`).

    Raises:
        ConfigError: the file cannot be read or breaks a rule; one line naming the file, the
            line and the fix.
    """
    path = Path(path).expanduser()
    if path.is_dir():
        raise ConfigError(
            f"{path} is a directory: give the path of a CSV file of hourly prices inside it"
        )
    if not path.is_file():
        raise ConfigError(
            f"{path} does not exist: give the path of a CSV file of hourly prices "
            "(timestamp,price or the standardized Datetime (UTC),Datetime (Local),Price (USD/MWh))"
        )
    resolved = str(path.resolve())
    return _cached_read(
        resolved,
        *_stamp(path),
        source=resolved,
        max_fill_hours=max_fill_hours,
        price_outliers=price_outliers,
    )


def _stamp(path: Path) -> tuple[int, int]:
    stat = path.stat()
    return stat.st_mtime_ns, stat.st_size


@functools.lru_cache(maxsize=16)
def _cached_read(
    path: str,
    mtime_ns: int,
    size: int,
    *,
    source: str,
    max_fill_hours: int = MAX_FILL_HOURS,
    price_outliers: str = "error",
) -> PriceSeries:
    # Keyed on the file's modification time and size: an edited file is read again. Every env
    # (and every copy the baselines and the evaluation make) shares one parsed series.
    raw = Path(path).read_bytes()
    digest = hashlib.sha256(raw).hexdigest()
    if path.endswith(".gz"):
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as exc:
            raise ConfigError(
                f"{path} is not a readable gzip file ({exc}): give a CSV file"
            ) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    series = read_prices(
        text, source=source, max_fill_hours=max_fill_hours, price_outliers=price_outliers
    )
    return dataclasses.replace(series, sha256=digest)


# ---------------------------------------------------------------------------------- parsing
@dataclasses.dataclass
class _Row:
    hour: int  # hours since 1970-01-01 00:00 UTC
    offset: int  # minutes
    price: float  # NaN: no price
    line: int


def _delimiter(first_line: str) -> str:
    counts = {d: first_line.count(d) for d in (",", ";", "\t")}
    best = max(counts, key=counts.get)
    return best if counts[best] else ","


def _parse_time(text: str) -> dt.datetime | None:
    text = text.strip()
    if not text:
        return None
    try:
        return dt.datetime.fromisoformat(text)
    except ValueError:
        return None


def _unit_factor(header: str | None) -> float:
    """$/kWh per unit of the file's prices: 1 for kWh, 1/1000 for MWh (the default)."""
    match = _UNIT.search(header or "")
    return 1.0 if match and match.group(1).lower() == "k" else 1e-3


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_prices(
    text: str,
    *,
    source: str = "<text>",
    max_fill_hours: int = MAX_FILL_HOURS,
    price_outliers: str = "error",
) -> PriceSeries:
    """Parse the text of a price file (see the module docstring); ``source`` names it in errors.

    ``price_outliers``: what to do with an outlier, one of :data:`PRICE_OUTLIERS`.
    """
    if price_outliers not in PRICE_OUTLIERS:
        raise ConfigError(
            f"price_outliers={price_outliers!r} is invalid: choose one of "
            f"{', '.join(PRICE_OUTLIERS)}"
        )
    lines = text.splitlines()
    first = next((line for line in lines if line.strip()), None)
    if first is None:
        raise ConfigError(f"{source} is empty: give one row per hour (timestamp,price)")
    reader = csv.reader(io.StringIO(text), delimiter=_delimiter(first))
    rows: list[_Row] = []
    header: list[str] | None = None
    columns = None
    standardized = False
    naive = False
    #: the first line with a UTC offset and the first without (a file must not mix them).
    first_of: dict[bool, int] = {}
    for number, cells in enumerate(reader, start=1):
        if not any(c.strip() for c in cells):
            continue  # blank line: dropped
        if columns is None:
            columns = len(cells)
            if columns not in (2, 3):
                raise ConfigError(
                    f"{source} line {number}: {columns} columns: give two (timestamp,price) or "
                    "the standardized three (Datetime (UTC),Datetime (Local),Price (USD/MWh))"
                )
            standardized = columns == 3
            # A header's price cell is text. A first row with a price (or a first cell that
            # starts like a date) is data, whose timestamp is checked below, not a header.
            first_cell = cells[0].strip()
            data_like = _is_number(cells[-1].strip()) or first_cell[:1].isdigit()
            if _parse_time(cells[0]) is None and not data_like:
                header = cells
                continue
        if len(cells) != columns:
            raise ConfigError(
                f"{source} line {number}: {len(cells)} cells where line {1 if header else number} "
                f"has {columns}: give every row the same columns (a decimal comma in a "
                "comma-separated file splits a price in two: write 45.3, not 45,3)"
            )
        row, row_naive = _parse_row(cells, number, source, standardized, first_of)
        naive = naive or row_naive
        rows.append(row)
    if not rows:
        raise ConfigError(f"{source} has a header but no rows: give one row per hour")
    factor = _unit_factor(header[-1] if header else None)
    return _assemble(
        rows,
        source,
        factor,
        naive=naive,
        max_fill_hours=max_fill_hours,
        price_outliers=price_outliers,
    )


def _parse_row(
    cells: list[str], number: int, source: str, standardized: bool, first_of: dict[bool, int]
) -> tuple[_Row, bool]:
    """One data line of a price file: its row, and whether its timestamp is naive (no offset).

    ``first_of``: the first line with a UTC offset and the first without (a file must not mix
    them), updated here.
    """
    naive = False
    stamp = _parse_time(cells[0])
    if stamp is None:
        raise ConfigError(
            f"{source} line {number}: {cells[0]!r} is not a timestamp: write ISO 8601, e.g. "
            "2024-01-01 00:00:00+00:00 (UTC) or 2024-01-01T01:00+01:00 (local with offset)"
        )
    aware = stamp.utcoffset() is not None
    first_of.setdefault(aware, number)
    if len(first_of) == 2:
        has, other = ("has a", "has none") if aware else ("has no", "has one")
        raise ConfigError(
            f"{source} line {number}: {cells[0].strip()} {has} UTC offset, line "
            f"{first_of[not aware]} {other}: timestamps with and without offsets are mixed, "
            "so the clock of those without cannot be known; write every timestamp with its "
            "offset (2024-01-01T01:00+01:00), or all in UTC"
        )
    if standardized:
        local = _parse_time(cells[1])
        if local is None or local.utcoffset() is None:
            raise ConfigError(
                f"{source} line {number}: {cells[1]!r} is not a local time with its UTC "
                "offset: write it like 2024-01-01 01:00:00+01:00"
            )
        utc = stamp if stamp.utcoffset() is not None else stamp.replace(tzinfo=dt.UTC)
        if utc != local:
            raise ConfigError(
                f"{source} line {number}: the local time {cells[1]} is not the instant of "
                f"the UTC time {cells[0]}: fix one of them"
            )
        offset = local.utcoffset()
    elif stamp.utcoffset() is None:
        naive = True
        utc, offset = stamp.replace(tzinfo=dt.UTC), dt.timedelta(0)
    else:
        utc, offset = stamp, stamp.utcoffset()
    if utc.minute or utc.second or utc.microsecond:
        raise ConfigError(
            f"{source} line {number}: {cells[0].strip()} is not on the hour: the plant steps "
            "hourly, so give one price per hour (average the quarter-hours first)"
        )
    cell = cells[-1].strip()
    if cell.lower() in _EMPTY:
        price = math.nan
    else:
        try:
            price = float(cell)
        except ValueError:
            raise ConfigError(
                f"{source} line {number}: the price {cell!r} is not a number: write a plain "
                "number with a decimal point (45.3), without thousands separators or currency"
            ) from None
        if not math.isfinite(price):
            raise ConfigError(
                f"{source} line {number}: the price {cell!r} is infinite: give a finite price "
                "or leave the cell empty"
            )
    hour = int((utc - _EPOCH).total_seconds()) // 3600
    return _Row(hour, int(offset.total_seconds()) // 60, price, number), naive


def _looks_like_dst(rows: list[_Row], hour: int, day_rows: int) -> bool:
    """Whether a naive ``hour`` that is missing or repeated is a daylight-saving change.

    Clocks change on a Sunday between 01:00 and 03:00 local time (Europe, North America,
    Australia); the day then has 23 (spring) or 25 (autumn) rows.
    """
    day = hour // 24
    sunday = (day + 3) % 7 == 6  # 1970-01-01 was a Thursday
    rows_that_day = sum(1 for r in rows if r.hour // 24 == day)
    return sunday and 1 <= hour % 24 <= 3 and rows_that_day == day_rows


def _show_hour(hour: int) -> str:
    return (_EPOCH + dt.timedelta(hours=hour)).strftime("%Y-%m-%d %H:%M")


def _outliers(
    rows: list[_Row], source: str, factor: float, price_outliers: str
) -> tuple[list[_Row], int]:
    """Apply the outlier rule (:data:`OUTLIER_MADS`) to the rows' prices (in the file's unit).

    Returns the rows (outliers clipped with ``clip``) and how many were clipped.
    """
    prices = np.array([r.price for r in rows], dtype=np.float64)
    priced = prices[~np.isnan(prices)]
    if priced.size == 0 or price_outliers == "keep":
        return rows, 0
    median = float(np.median(priced))
    mad = max(float(np.median(np.abs(priced - median))), MIN_OUTLIER_MAD / factor)
    low, high = median - OUTLIER_MADS * mad, median + OUTLIER_MADS * mad
    far = [r for r in rows if not math.isnan(r.price) and not low <= r.price <= high]
    if not far:
        return rows, 0
    if price_outliers == "error":
        first = min(far, key=lambda r: r.line)
        unit = "kWh" if factor == 1.0 else "MWh"
        more = f" (and {len(far) - 1} more)" if len(far) > 1 else ""
        raise ConfigError(
            f"{source} line {first.line}: the price {first.price:g} per {unit} is an outlier"
            f"{more}: {abs(first.price - median) / mad:.3g} median absolute deviations from the "
            f"file's median {median:g} (more than {OUTLIER_MADS:g} are refused): fix the cell, or "
            f"set price_outliers=clip (to the median +- {OUTLIER_MADS:g} MAD) or price_outliers=keep"
        )
    clipped = [
        dataclasses.replace(r, price=min(max(r.price, low), high)) if not math.isnan(r.price) else r
        for r in rows
    ]
    return clipped, len(far)


def _assemble(
    rows: list[_Row],
    source: str,
    factor: float,
    *,
    naive: bool,
    max_fill_hours: int,
    price_outliers: str = "error",
) -> PriceSeries:
    rows.sort(key=lambda r: r.hour)  # out of order: sorted (stable: file order among equals)
    # Before the duplicates are compared and the gaps filled: an interpolation never spreads
    # an outlier into the hours around it.
    rows, clipped = _outliers(rows, source, factor, price_outliers)
    kept, dropped = _hourly_rows(rows, source, naive=naive, max_fill_hours=max_fill_hours)

    prices = np.array([r.price for r in kept], dtype=np.float64)
    offsets = np.array([r.offset for r in kept], dtype=np.int64)
    hours = np.array([r.hour for r in kept], dtype=np.int64)
    priced = np.flatnonzero(~np.isnan(prices))
    if priced.size == 0:
        raise ConfigError(f"{source} has no prices, only empty cells: give one price per hour")
    # Empty at the start or the end: dropped (the series is cut to the priced hours).
    lo, hi = priced[0], priced[-1] + 1
    prices, offsets, hours = prices[lo:hi], offsets[lo:hi], hours[lo:hi]
    lines = [r.line for r in kept[lo:hi]]
    empty = np.isnan(prices)
    filled = int(empty.sum())
    if filled:
        # Runs of empty hours: at most max_fill_hours each, filled by linear interpolation.
        edges = np.diff(np.concatenate([[0], empty.astype(np.int8), [0]]))
        for start, stop in zip(
            np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True
        ):
            if stop - start > max_fill_hours:
                raise ConfigError(
                    f"{source} line {lines[start]}: {stop - start} consecutive hours have no "
                    f"price from {_show_hour(int(hours[start]))} UTC; gaps of at most "
                    f"{max_fill_hours} h are filled: give the prices, or cut the file at the gap"
                )
        index = np.arange(len(prices))
        prices[empty] = np.interp(index[empty], index[~empty], prices[~empty])
    prices = prices * factor
    _check_unit(prices, source, factor)
    first = _EPOCH + dt.timedelta(hours=int(hours[0]))
    return PriceSeries(
        source=source,
        first_hour=first,
        prices=prices,
        utc_offset_minutes=offsets,
        filled_hours=filled,
        dropped_duplicates=dropped,
        clipped_outliers=clipped,
    )


def _hourly_rows(
    rows: list[_Row], source: str, *, naive: bool, max_fill_hours: int
) -> tuple[list[_Row], int]:
    """The sorted rows one per hour: a repeat with the same price dropped (counted), a short gap
    filled with placeholders (empty prices, interpolated later), the rest one-line errors."""
    kept: list[_Row] = [rows[0]]
    dropped = 0
    dst_fix = (
        "these look like local times with daylight saving: write each timestamp with its UTC "
        "offset (2024-03-31T03:00+02:00) or in UTC"
    )
    for row in rows[1:]:
        last = kept[-1]
        if row.hour == last.hour:
            if naive and _looks_like_dst(rows, row.hour, 25):
                raise ConfigError(
                    f"{source} line {row.line}: {_show_hour(row.hour)} appears twice (first on "
                    f"line {last.line}) on a day of 25 hours: {dst_fix}"
                )
            same = row.price == last.price or (math.isnan(row.price) and math.isnan(last.price))
            if not same:
                raise ConfigError(
                    f"{source} line {row.line}: the hour {_show_hour(row.hour)} UTC is given "
                    f"again (first on line {last.line}) with another price ({row.price:g} vs "
                    f"{last.price:g}): remove the wrong row"
                )
            dropped += 1  # a repeat with the same price: dropped
            continue
        gap = row.hour - last.hour - 1
        if naive and gap == 1 and _looks_like_dst(rows, last.hour + 1, 23):
            raise ConfigError(
                f"{source} line {row.line}: {_show_hour(last.hour + 1)} is missing on a day of "
                f"23 hours: {dst_fix}"
            )
        if gap > max_fill_hours:
            raise ConfigError(
                f"{source} line {row.line}: {gap} hours are missing after {_show_hour(last.hour)} "
                f"UTC (line {last.line}); gaps of at most {max_fill_hours} h are filled: add the "
                "missing hours to the file, or cut the file at the gap"
            )
        for k in range(gap):  # short gap: placeholders, filled below
            kept.append(_Row(last.hour + 1 + k, last.offset, math.nan, row.line))
        kept.append(row)
    return kept, dropped


def _check_unit(prices: np.ndarray, source: str, factor: float) -> None:
    """A median price outside :data:`PLAUSIBLE_MEDIAN` $/kWh: the unit is plainly off."""
    median = float(np.median(np.abs(prices)))
    low, high = PLAUSIBLE_MEDIAN
    if not low <= median <= high:
        unit = "kWh" if factor == 1.0 else "MWh"
        hint = (
            "if the file is in $/MWh, name the unit in the price column's header: Price (USD/MWh)"
            if median > high
            else "if the file is in $/kWh, name the unit in the price column's header: price ($/kWh)"
        )
        raise ConfigError(
            f"{source}: the median price is {median:.4g} $/kWh, read as per {unit} "
            f"(plausible: {low} to {high} $/kWh): the unit is plainly off; {hint}"
        )
