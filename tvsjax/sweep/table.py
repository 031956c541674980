"""Result tables: one row per design point (parameters, KPIs, status), written and read as Parquet
or CSV.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from tvsjax._errors import UserError
from tvsjax._io import atomic_write
from tvsjax.sweep.spec import SweepSpec

# --- tables --------------------------------------------------------------------------------------


def status_flags(code: int) -> str:
    """Names of the `Status` flags in `code`, joined by "|" ("OK" if none)."""
    from tvsjax.simulate import Status

    names = [f.name for f in Status if f.value and (int(code) & f.value)]
    return "|".join(names) or "OK"


def columns(spec: SweepSpec) -> list[str]:
    """Column names of the results table, in order."""
    return ["index", *spec.names, *spec.kpis, "status", "status_flags"]


def chunk_table(
    spec: SweepSpec, cid: int, values: np.ndarray, kpis: np.ndarray, status: np.ndarray
) -> dict[str, np.ndarray]:
    """The table rows of chunk `cid` (a dict of equal-length columns, in `columns` order)."""
    start = cid * spec.chunk
    m = values.shape[0]
    t: dict[str, np.ndarray] = {"index": np.arange(start, start + m, dtype=np.int64)}
    for j, name in enumerate(spec.names):
        t[name] = np.asarray(values[:, j], dtype=np.float64)
    for k, name in enumerate(spec.kpis):
        t[name] = np.asarray(kpis[:, k], dtype=np.float64)
    t["status"] = np.asarray(status, dtype=np.int64)
    t["status_flags"] = np.asarray([status_flags(s) for s in status], dtype=object)
    return t


def table_format(requested: str) -> str:
    """ "parquet" or "csv" for a `sweep.format` ("auto": parquet if pyarrow imports)."""
    if requested == "csv":
        return "csv"
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        if requested == "parquet":
            raise UserError(
                "sweep.format = 'parquet' needs pyarrow: pip install 'tvsjax[parquet]' (or "
                "use format = 'csv' / 'auto')"
            ) from None
        return "csv"
    return "parquet"


def write_table(path: str | os.PathLike, table: Mapping[str, np.ndarray], fmt: str) -> None:
    """Write a table atomically as Parquet or CSV (floats as shortest round-trip text)."""
    if fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        arrays = {}
        for k, v in table.items():
            arrays[k] = pa.array(list(v), type=pa.string()) if v.dtype == object else pa.array(v)
        buf = io.BytesIO()
        pq.write_table(pa.table(arrays), buf)
        with atomic_write(path, "wb") as fh:
            fh.write(buf.getvalue())
        return
    with atomic_write(path, "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh)
        keys = list(table)
        w.writerow(keys)
        cols = [table[k] for k in keys]
        for i in range(len(cols[0]) if cols else 0):
            w.writerow([format_cell(c[i]) for c in cols])


def format_cell(v) -> str:
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return str(v)


def read_table(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a results (or part) table written by `write_table` (by its suffix)."""
    path = Path(path)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        tab = pq.read_table(path)
        out = {}
        for name in tab.column_names:
            col = tab.column(name).to_pylist()
            out[name] = np.asarray(col, dtype=object if name == "status_flags" else None)
        return out
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    out = {}
    for j, name in enumerate(header):
        raw = [r[j] for r in body]
        if name == "status_flags":
            out[name] = np.asarray(raw, dtype=object)
        elif name in ("index", "status"):
            out[name] = np.asarray([int(x) for x in raw], dtype=np.int64)
        else:
            out[name] = np.asarray([float(x) for x in raw], dtype=np.float64)
    return out


def concat_tables(tables: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    keys = list(tables[0])
    return {k: np.concatenate([np.asarray(t[k]) for t in tables]) for k in keys}
