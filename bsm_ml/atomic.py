"""Atomic file writes: the one place where a file is written under a temporary name and renamed.

Every finished file of a run is written to a hidden temporary name beside its destination
(``.NAME.PID.tmp``) and renamed into place with ``os.replace``, so a file that exists is
complete: a killed run leaves at most such hidden files, which readers, ``bsm-ml status`` and
the resume logic ignore. If writing fails (disk full, an interrupt), the temporary file is
removed and the error is passed on.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

__all__ = ["atomic_path", "temporary_name", "write_text_atomic", "write_bytes_atomic",
           "write_csv_atomic", "save_figure_atomic"]


def temporary_name(path) -> Path:
    """The hidden temporary name beside ``path`` that a write in progress uses."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path to write to; on success it is renamed to ``path``.

    >>> with atomic_path("table.parquet") as tmp:   # doctest: +SKIP
    ...     df.to_parquet(tmp)
    """
    path = Path(path)
    tmp = temporary_name(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(err, OSError) and err.errno is not None:
            # Name the file the user asked for, not the temporary file that is gone.
            raise type(err)(err.errno, err.strerror, str(path)) from err
        raise


def write_text_atomic(path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_bytes_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_csv_atomic(path, frame, **to_csv_kwargs) -> None:
    """Write the pandas DataFrame ``frame`` to ``path`` as CSV atomically."""
    with atomic_path(path) as tmp:
        frame.to_csv(tmp, **to_csv_kwargs)


def save_figure_atomic(fig, path, **savefig_kwargs) -> None:
    """Save the matplotlib figure ``fig`` to ``path`` atomically.

    The format comes from the name the user asked for (``.png``, ``.pdf``, ...), not from the
    temporary name, which ends in ``.tmp``.
    """
    fmt = Path(path).suffix.lstrip(".") or None
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=fmt, **savefig_kwargs)
