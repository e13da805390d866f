"""The policy results table: one CSV row per run, its schema, validated appends and reads.

Columns (`RESULT_COLUMNS`, in file order):

| column | type | range |
|---|---|---|
| task, source, action_mode, commit, config_hash | str | non-empty; action_mode residual or absolute; config_hash 12 hex digits |
| seed | int | any |
| timesteps | int | > 0, the requested budget (part of the run's identity) |
| timesteps_run | int | >= timesteps, environment steps PPO actually took (whole rollouts); empty in files written before it existed |
| wall_time_s | float | finite, >= 0 |
| sr10, sr5, sr3 | float | finite fractions in [0, 1], sr10 >= sr5 >= sr3 |
| eval_episodes | int | > 0 |

Each run directory also keeps its periodic evaluations, `evaluations.csv` (`EVALUATION_COLUMNS`: timesteps, the
environment steps at the evaluation, an int > 0; sr10, sr5, sr3 as above; episodes, how many evaluation episodes
gave them, an int > 0), appended by `append_evaluation_row` and read by `read_evaluations`; files written before
`episodes` was recorded (`LEGACY_EVALUATION_COLUMNS`) are still read (episodes missing).

`results_frame` gives rows as a pandas DataFrame typed by `SCHEMA`, which `dhoi_bench.leaderboard` aggregates
with groupby. Every row is validated when written (`append_result_row` raises `ValidationError`) and when read (`read_results`
raises `FormatError` naming the line, or with `skip_bad_rows=True` skips and counts it). Appends are atomic and
safe under concurrent writers: one `write()` of the whole line under an fcntl lock on `<file>.lock`, then fsync.
"""
from __future__ import annotations

import csv
import fcntl
import io
import math
import os
import re
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import pandas as pd

from dhoi_bench.core.errors import FormatError, MissingFileError, ValidationError
from dhoi_bench.core.files import atomic_write_bytes

RESULT_COLUMNS: tuple[str, ...] = ("task", "source", "seed", "action_mode", "timesteps", "timesteps_run",
                                   "wall_time_s", "commit", "config_hash", "sr10", "sr5", "sr3", "eval_episodes")
# Header of files written before `timesteps_run` was recorded; still read (timesteps_run = None).
LEGACY_COLUMNS: tuple[str, ...] = tuple(c for c in RESULT_COLUMNS if c != "timesteps_run")
SR_COLUMNS = ("sr10", "sr5", "sr3")
_INT_COLUMNS = ("seed", "timesteps", "timesteps_run", "eval_episodes")
_FLOAT_COLUMNS = ("wall_time_s", *SR_COLUMNS)
_STR_COLUMNS = ("task", "source", "action_mode", "commit", "config_hash")
_HASH = re.compile(r"[0-9a-f]{12}")
# pandas dtypes of the columns (timesteps_run is nullable: empty in legacy rows).
SCHEMA: dict[str, str] = {"task": "string", "source": "string", "seed": "int64", "action_mode": "string",
                          "timesteps": "int64", "timesteps_run": "Int64", "wall_time_s": "float64",
                          "commit": "string", "config_hash": "string", "sr10": "float64", "sr5": "float64",
                          "sr3": "float64", "eval_episodes": "int64"}
# What identifies a run in the table: a later row with the same key replaces an earlier one.
RUN_KEY: list[str] = ["action_mode", "timesteps", "source", "task", "seed"]


@dataclass(frozen=True)
class ResultsFile:
    """What `read_results` read: the valid rows in file order and the lines it skipped ('path:line: why')."""

    rows: tuple[dict[str, Any], ...]
    skipped: tuple[str, ...]


def validate_row(row: dict[str, Any]) -> None:
    """Raise `ValidationError` naming the column when `row` breaks the schema (module docstring)."""
    missing = [c for c in RESULT_COLUMNS if c not in row]
    if missing:
        raise ValidationError(f"results row: missing columns {missing}")
    for c in _STR_COLUMNS:
        if not isinstance(row[c], str) or not row[c]:
            raise ValidationError(f"results row: {c} = {row[c]!r}, expected a non-empty string")
    if row["action_mode"] not in ("residual", "absolute"):
        raise ValidationError(f"results row: action_mode = {row['action_mode']!r}, expected residual or absolute")
    if not _HASH.fullmatch(row["config_hash"]):
        raise ValidationError(f"results row: config_hash = {row['config_hash']!r}, expected 12 hex digits")
    for c in _INT_COLUMNS:
        v = row[c]
        if c == "timesteps_run" and v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValidationError(f"results row: {c} = {v!r}, expected an integer")
    for c in ("timesteps", "eval_episodes"):
        if row[c] <= 0:
            raise ValidationError(f"results row: {c} = {row[c]}, expected > 0")
    if row["timesteps_run"] is not None and row["timesteps_run"] < row["timesteps"]:
        raise ValidationError(f"results row: timesteps_run = {row['timesteps_run']} is below the budget "
                              f"timesteps = {row['timesteps']}")
    for c in _FLOAT_COLUMNS:
        v = row[c]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValidationError(f"results row: {c} = {v!r}, expected a finite number")
    if row["wall_time_s"] < 0:
        raise ValidationError(f"results row: wall_time_s = {row['wall_time_s']}, expected >= 0")
    _check_sr(row, "results row")


def _check_sr(row: dict[str, Any], what: str) -> None:
    """SR@10/5/3 of `row` are finite fractions in [0, 1] with sr10 >= sr5 >= sr3 (else `ValidationError`)."""
    for c in SR_COLUMNS:
        v = row[c]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValidationError(f"{what}: {c} = {v!r}, expected a finite number")
        if not 0.0 <= v <= 1.0:
            raise ValidationError(f"{what}: {c} = {v}, expected a fraction in [0, 1] (not percent)")
    if not row["sr10"] >= row["sr5"] >= row["sr3"]:
        raise ValidationError(f"{what}: sr10 >= sr5 >= sr3 fails ({row['sr10']}, {row['sr5']}, {row['sr3']}): "
                              "a tighter threshold cannot succeed more often")


def results_frame(rows: list[dict[str, Any]]) -> pd.DataFrame:
    """The rows as a DataFrame typed by `SCHEMA` (the columns the rows have, in file order).

    Raises:
        ValidationError: an SR column holds a value outside [0, 1] or a non-finite one (naming the row).
    """
    df = pd.DataFrame.from_records(list(rows))
    df = df.astype({c: t for c, t in SCHEMA.items() if c in df.columns})
    for c in (c for c in SR_COLUMNS if c in df.columns):
        bad = ~df[c].between(0.0, 1.0)  # NaN is outside too
        if bad.any():
            i = int(bad.to_numpy().argmax())
            raise ValidationError(f"results row {i}: {c} = {df[c].iloc[i]}, expected a finite fraction in [0, 1]")
    return df


@contextmanager
def locked(path: Path, exclusive: bool) -> Iterator[None]:
    """Hold an fcntl lock on `path`.lock (a separate file, so readers never see a half-replaced table)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a+") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        try:
            yield
        finally:
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)


def _format(value: Any, column: str) -> str:
    if value is None:
        return ""
    if column in SR_COLUMNS:
        return f"{float(value):.4f}"
    if column == "wall_time_s":
        return f"{float(value):.1f}"
    return str(value)


def _csv_line(values: list[str]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(values)
    return buf.getvalue()


def append_csv(path: Path, columns: tuple[str, ...], row: dict[str, Any]) -> None:
    """Append one row under an exclusive lock: one write() of the whole line, then fsync."""
    missing = [c for c in columns if c not in row]
    if missing:
        raise ValidationError(f"results row for {path}: missing columns {missing}")
    header = _csv_line(list(columns))
    line = _csv_line([_format(row[c], c) for c in columns])
    with locked(path, exclusive=True):
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        try:
            size = os.fstat(fd).st_size
            if size == 0:
                line = header + line
            else:
                with open(path, "rb") as f:
                    first = f.readline().decode("utf-8", errors="replace")
                    f.seek(size - 1)
                    last = f.read(1)
                if first != header:
                    raise FormatError(f"{path}: header {first.strip()[:80]!r} differs from {header.strip()!r}; "
                                      "write to another --results file")
                if last != b"\n":  # a writer died mid-line: start a fresh line
                    line = "\n" + line
            os.write(fd, line.encode())
            os.fsync(fd)
        finally:
            os.close(fd)


def append_result_row(path: Path, row: dict[str, Any]) -> None:
    """Validate `row` and append it to the results CSV; safe under concurrent writers (processes, hosts on a
    POSIX-locking file system)."""
    validate_row(row)
    append_csv(Path(path), RESULT_COLUMNS, row)


def _parse(values: list[str], columns: tuple[str, ...]) -> dict[str, Any]:
    if len(values) != len(columns):
        raise ValueError(f"{len(values)} fields, expected {len(columns)}")
    row: dict[str, Any] = dict(zip(columns, values))
    row.setdefault("timesteps_run", "")
    for c in _INT_COLUMNS:
        row[c] = None if c == "timesteps_run" and row[c] == "" else int(row[c])
    for c in _FLOAT_COLUMNS:
        row[c] = float(row[c])
    row = {c: row[c] for c in RESULT_COLUMNS}
    validate_row(row)
    return row


def read_results(path: Path, skip_bad_rows: bool = False) -> ResultsFile:
    """The rows of a results CSV (typed and validated), in file order; a missing file has none.

    Raises:
        FormatError: the file is not UTF-8 text, has another header, or has a row that does not parse or breaks
            the schema (naming the line) - unless `skip_bad_rows`, which skips and reports such rows.
    """
    path = Path(path)
    if not path.is_file():
        return ResultsFile((), ())
    with locked(path, exclusive=False):
        raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FormatError(f"{path}: not a results CSV (not UTF-8 text at byte {exc.start}); restore it from git or "
                          "point --results at another directory") from exc
    if not text.strip():
        raise FormatError(f"{path}: empty results file (no header, no rows); restore it from git or delete it")
    reader = csv.reader(io.StringIO(text))
    try:
        header = tuple(next(reader, ()))
    except csv.Error as exc:
        raise FormatError(f"{path}: not a results CSV ({exc})") from exc
    if header not in (RESULT_COLUMNS, LEGACY_COLUMNS):
        raise FormatError(f"{path}: header {list(header)[:4]}... is not the policy results header "
                          f"{','.join(RESULT_COLUMNS)}")
    rows, skipped = [], []
    for lineno in range(2, 1 << 62):
        try:
            values = next(reader)
        except StopIteration:
            break
        except csv.Error as exc:
            values, err = None, exc
        if values == []:
            continue
        try:
            if values is None:
                raise ValueError(str(err))
            rows.append(_parse(values, header))
        except (ValueError, ValidationError) as exc:
            where = f"{path}:{lineno}: {exc}"
            if not skip_bad_rows:
                raise FormatError(f"{where}; fix or delete the line, or pass --skip-bad-rows") from exc
            skipped.append(where)
    return ResultsFile(tuple(rows), tuple(skipped))


# ------------------------------------------------------------------------- periodic evaluations of one run
EVALUATION_COLUMNS: tuple[str, ...] = ("timesteps", "sr10", "sr5", "sr3", "episodes")
LEGACY_EVALUATION_COLUMNS: tuple[str, ...] = ("timesteps", "sr10", "sr5", "sr3")
EVALUATION_SCHEMA: dict[str, str] = {"timesteps": "int64", "sr10": "float64", "sr5": "float64", "sr3": "float64",
                                     "episodes": "Int64"}


def validate_evaluation_row(row: dict[str, Any]) -> None:
    """Raise `ValidationError` naming the column when a periodic evaluation breaks `EVALUATION_COLUMNS`' schema
    (module docstring); `episodes` may be None only in rows read from a legacy file."""
    missing = [c for c in EVALUATION_COLUMNS if c not in row]
    if missing:
        raise ValidationError(f"periodic evaluation: missing columns {missing}")
    for c in ("timesteps", "episodes"):
        v = row[c]
        if c == "episodes" and v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ValidationError(f"periodic evaluation: {c} = {v!r}, expected an integer > 0")
    _check_sr(row, "periodic evaluation")


def append_evaluation_row(path: Path, row: dict[str, Any]) -> None:
    """Validate one periodic evaluation and append it to a run's `evaluations.csv` (under the file's lock).

    A legacy file (header `LEGACY_EVALUATION_COLUMNS`, written before `episodes` was recorded) is first rewritten
    with this row's `episodes` on each earlier line: a run directory is named by its config hash, which fixes the
    periodic evaluation's episodes, so its earlier evaluations used the same number."""
    validate_evaluation_row(row)
    if row["episodes"] is None:
        raise ValidationError("periodic evaluation: episodes = None; a new evaluation records its episodes")
    path = Path(path)
    with locked(path, exclusive=True):
        text = path.read_text() if path.is_file() else ""
        if text.startswith(_csv_line(list(LEGACY_EVALUATION_COLUMNS))):
            lines = [ln for ln in text.splitlines()[1:] if ln.strip()]
            new = _csv_line(list(EVALUATION_COLUMNS)) + "".join(f"{ln},{row['episodes']}\n" for ln in lines)
            atomic_write_bytes(path, lambda f: f.write(new.encode()))
    append_csv(path, EVALUATION_COLUMNS, row)


def read_evaluations(path: Path, skip_bad_rows: bool = False) -> tuple[pd.DataFrame, tuple[str, ...]]:
    """The periodic evaluations of one run: (frame typed by `EVALUATION_SCHEMA`, one row per evaluated step in
    increasing `timesteps`; the lines skipped, 'path:line: why').

    A step evaluated twice (a resumed run redoes the steps after its last checkpoint) keeps its last line; a
    legacy file's `episodes` are missing (<NA>).

    Raises:
        MissingFileError: no file at `path`.
        FormatError: not UTF-8 text, another header, no evaluations, or a line that does not parse or breaks the
            schema (naming the line) - unless `skip_bad_rows`, which skips and reports such lines.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"{path}: no periodic evaluations (written by `dhoi-bench rl` every "
                               "PpoSettings.eval_every steps)")
    with locked(path, exclusive=False):
        raw = path.read_bytes()
    try:
        lines = list(csv.reader(io.StringIO(raw.decode("utf-8"))))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise FormatError(f"{path}: not a periodic evaluations CSV ({exc})") from exc
    header = tuple(lines[0]) if lines else ()
    if header not in (EVALUATION_COLUMNS, LEGACY_EVALUATION_COLUMNS):
        raise FormatError(f"{path}: header {list(header)[:5]} is not the periodic evaluations header "
                          f"{','.join(EVALUATION_COLUMNS)}; restore the run directory or delete the file")
    rows, skipped = [], []
    for lineno, values in enumerate(lines[1:], start=2):
        if not values:
            continue
        try:
            if len(values) != len(header):
                raise ValueError(f"{len(values)} fields, expected {len(header)}")
            row: dict[str, Any] = dict(zip(header, values))
            episodes = row.get("episodes", "")
            row = {"timesteps": int(row["timesteps"]), **{c: float(row[c]) for c in SR_COLUMNS},
                   "episodes": None if episodes == "" else int(episodes)}
            validate_evaluation_row(row)
            rows.append(row)
        except (ValueError, ValidationError) as exc:
            where = f"{path}:{lineno}: {exc}"
            if not skip_bad_rows:
                raise FormatError(f"{where}; fix or delete the line, or pass --skip-bad-rows") from exc
            skipped.append(where)
    if not rows and not skipped:
        raise FormatError(f"{path}: periodic evaluations file with no rows; delete it or restore the run directory")
    df = pd.DataFrame.from_records(rows, columns=list(EVALUATION_COLUMNS)).astype(EVALUATION_SCHEMA)
    df = df.drop_duplicates("timesteps", keep="last").sort_values("timesteps", kind="stable").reset_index(drop=True)
    return df, tuple(skipped)
