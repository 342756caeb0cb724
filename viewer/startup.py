"""Start-up of the `view` command: what a one-shot process need not import.

pyarrow imports pandas (about 0.25 s) on its first conversion of a numpy array, only to ask whether the array is a
pandas Series. The viewer never hands pyarrow a pandas object, so the command lets pyarrow find no pandas once; pyarrow
remembers the answer, and pandas itself stays importable for anything else in the process.
"""

from __future__ import annotations

import sys


class _NoPandasFinder:
    """An import finder that answers, for pandas only, as if pandas were not installed."""

    @staticmethod
    def find_spec(name, path=None, target=None):
        if name == "pandas" or name.startswith("pandas."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


def pyarrow_without_pandas() -> None:
    """Make pyarrow settle, now, that there is no pandas (a no-op when pandas is already loaded)."""
    if "pandas" in sys.modules:
        return
    import numpy as np
    import pyarrow as pa

    finder = _NoPandasFinder()
    sys.meta_path.insert(0, finder)
    try:
        pa.array(np.zeros(1, np.int8))  # pyarrow's one look for pandas
    finally:
        sys.meta_path.remove(finder)
