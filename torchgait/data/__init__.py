"""Reading torchgait datasets (`torchgait dataset CONFIG --out DIR`), lazily.

    from torchgait.data import open_dataset

    with open_dataset("runs/my_dataset") as ds:        # DIR or DIR/dataset.h5
        print(len(ds), ds.counts())                    # variants, {status: n}
        ok = ds.filter(status="converged", slope=(0.0, 0.1), stature=1.7)
        rows = ok.index                                # list of dicts, one per variant
        for name, q in ok.arrays("q", as_torch=True):  # (T, 31) tensors, one at a time
            ...
        v = ds.variant(ok.names[0])                    # one variant: v["zmp"], v.summary

Only the index (one small array per column, /index in dataset.h5) is read when the
dataset is opened; a variant's arrays are read from the file when asked for. Views from
`filter` share the open file; closing the dataset (or leaving the `with`) closes it.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np

__all__ = ["Dataset", "VariantData", "open_dataset"]


def open_dataset(path) -> Dataset:
    """Open a dataset directory (or its dataset.h5) read-only."""
    p = Path(path)
    if p.is_dir():
        p = p / "dataset.h5"
    if not p.is_file():
        raise FileNotFoundError(f"{str(p)!r}: no dataset.h5 (write one with `torchgait dataset "
                                "CONFIG --out DIR`)")
    import h5py

    from ..export.dataset import FORMAT, read_array

    f = h5py.File(p, "r")
    try:
        if f.attrs.get("format") != FORMAT:
            raise ValueError(f"{str(p)!r} is not a torchgait dataset (format attribute "
                             f"{f.attrs.get('format')!r}, expected {FORMAT!r})")
        cols = {str(c): read_array(f["index"][str(c)]) for c in f["index"].attrs["columns"]}
    except Exception:
        f.close()
        raise
    return Dataset(f, cols, np.arange(len(cols["name"])), p)


class VariantData:
    """One variant's group: `v[key]` reads that array; `summary`, `params`, `row` from attrs."""

    def __init__(self, group, row: dict):
        self._g, self.row = group, row

    @property
    def name(self) -> str:
        return self.row["name"]

    @property
    def status(self) -> str:
        return self.row["status"]

    def keys(self) -> list[str]:
        return list(self._g.keys())

    def __contains__(self, key) -> bool:
        return key in self._g

    def __getitem__(self, key) -> np.ndarray:
        return self.get(key)

    def get(self, key: str, as_torch: bool = False, dtype=None):
        """The array `key` (a results.npz key) as numpy, or a torch tensor (not for names)."""
        from ..export.dataset import read_array

        if key not in self._g:
            why = " (its solve raised: status error)" if self.status == "error" else ""
            raise KeyError(f"variant {self.name!r} has no array {key!r}{why}; "
                           f"it has: {', '.join(self.keys()) or 'none'}")
        a = read_array(self._g[key])
        if as_torch:
            import torch

            if a.dtype.kind == "U":
                raise TypeError(f"{key!r} holds names; read it with as_torch=False")
            return torch.as_tensor(a, dtype=dtype)
        return a

    def load(self) -> dict[str, np.ndarray]:
        """Every array, as numpy.load(results.npz) would give them."""
        return {k: self.get(k) for k in self.keys()}

    @property
    def summary(self) -> dict:
        """The solver's summary.json of this variant ({} for status error)."""
        s = self._g.attrs.get("summary_json")
        return json.loads(s) if s is not None else {}

    @property
    def params(self) -> dict:
        return self.summary.get("params", {})


def _match(values: np.ndarray, cond, col: str) -> np.ndarray:
    """Rows of `values` that meet cond: a (lo, hi) tuple (inclusive, None = open), a list or
    set (membership), a callable (array -> bool array) or a value (equality; floats within
    1e-9 relative)."""
    if callable(cond):
        return np.asarray(cond(values), dtype=bool)
    if isinstance(cond, tuple):
        if len(cond) != 2:
            raise ValueError(f"filter {col}={cond!r}: a range is a (lo, hi) tuple")
        lo, hi = cond
        ok = np.ones(len(values), dtype=bool)
        if lo is not None:
            ok &= values >= lo
        if hi is not None:
            ok &= values <= hi
        return ok
    if isinstance(cond, (list, set, frozenset)):
        ok = np.zeros(len(values), dtype=bool)
        for c in cond:
            ok |= _match(values, c, col)
        return ok
    if values.dtype.kind == "f" and isinstance(cond, (int, float)):
        return np.isclose(values, float(cond), rtol=1e-9, atol=1e-12)
    return values == cond


class Dataset:
    """A dataset or a filtered view of one. Rows follow the sweep order.

    names: the variants' names. index: their rows, a list of dicts (column -> value; nan
    for a metric that is not defined, -1 for a missing count). columns: the column names.
    """

    def __init__(self, file, cols: dict, rows: np.ndarray, path: Path):
        self._f, self._cols, self._rows, self.path = file, cols, rows, path

    # ---- file
    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def attrs(self) -> dict:
        """The dataset's root attributes: config_yaml, config_hash, versions_json, ..."""
        return {k: (v.item() if hasattr(v, "item") else v) for k, v in self._f.attrs.items()}

    # ---- index
    def __len__(self) -> int:
        return len(self._rows)

    @property
    def columns(self) -> list[str]:
        return list(self._cols)

    def column(self, name: str) -> np.ndarray:
        """One index column over this view's rows, as a numpy array."""
        if name not in self._cols:
            raise KeyError(f"no index column {name!r}; columns: {', '.join(self._cols)}")
        return self._cols[name][self._rows]

    @property
    def names(self) -> list[str]:
        return self.column("name").tolist()

    @property
    def index(self) -> list[dict]:
        cols = {c: a[self._rows].tolist() for c, a in self._cols.items()}
        return [{c: cols[c][i] for c in cols} for i in range(len(self))]

    def to_pandas(self):
        """The index as a pandas DataFrame (needs pandas)."""
        import pandas as pd

        return pd.DataFrame({c: a[self._rows] for c, a in self._cols.items()})

    def counts(self) -> dict[str, int]:
        return dict(Counter(self.column("status").tolist()))

    def filter(self, status=None, **conditions) -> Dataset:
        """A view of the rows that meet every condition.

        status: a status or a list of them. conditions: column=value (floats equal to
        1e-9 relative), column=(lo, hi) (inclusive; None leaves a side open),
        column=[v1, v2] (any of), column=callable(array) -> bool array. A column name
        that is not a Python identifier: `ds.filter(**{"plan.end_toe[0]": 0.5})`.
        """
        if status is not None:
            conditions["status"] = [status] if isinstance(status, str) else list(status)
        ok = np.ones(len(self), dtype=bool)
        for col, cond in conditions.items():
            ok &= _match(self.column(col), cond, col)
        return Dataset(self._f, self._cols, self._rows[ok], self.path)

    # ---- arrays
    def variant(self, name: str) -> VariantData:
        """One variant of this view by name (its arrays are read when asked for)."""
        where = np.flatnonzero(self.column("name") == name)
        if not len(where):
            raise KeyError(f"no variant {name!r} in this dataset view ({len(self)} variants)")
        i = self._rows[where[0]]
        row = {c: a[i].item() if hasattr(a[i], "item") else a[i] for c, a in self._cols.items()}
        return VariantData(self._f["variants"][name], row)

    def __iter__(self) -> Iterator[VariantData]:
        for n in self.names:
            yield self.variant(n)

    def arrays(self, key: str, as_torch: bool = False, dtype=None) -> Iterator[tuple[str, object]]:
        """(name, array) for each variant of the view that has `key`, read one at a time.

        Variants with status error have no arrays and are passed over.
        """
        for v in self:
            if key in v:
                yield v.name, v.get(key, as_torch=as_torch, dtype=dtype)

    def __repr__(self) -> str:
        c = ", ".join(f"{k} {n}" for k, n in self.counts().items())
        return f"<torchgait Dataset {str(self.path)!r}: {len(self)} variants ({c})>"
