"""Atomic writes (bsm_ml.atomic): a file that exists is complete, a failed write leaves the old
file and no temporary file behind."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from bsm_ml.atomic import (  # noqa: E402
    atomic_path,
    save_figure_atomic,
    write_csv_atomic,
    write_text_atomic,
)


def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    dest = tmp_path / "table.csv"
    write_text_atomic(dest, "old\n")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(dest) as tmp:
            tmp.write_text("half of the new")
            raise KeyboardInterrupt
    assert dest.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.csv"]


def test_os_error_names_the_destination(tmp_path):
    dest = tmp_path / "missing_dir" / "report.md"
    with pytest.raises(FileNotFoundError, match="missing_dir/report.md"):
        write_text_atomic(dest, "x")


def test_csv_round_trip(tmp_path):
    frame = pd.DataFrame({"b": [1.0, 1.25], "n": [3, 4]})
    write_csv_atomic(tmp_path / "t.csv", frame, index=False)
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "t.csv"), frame)


@pytest.mark.parametrize("suffix, magic", [(".png", b"\x89PNG"), (".pdf", b"%PDF")])
def test_figure_format_from_the_destination_name(tmp_path, suffix, magic):
    """The temporary name ends in .tmp; the format must follow the name asked for."""
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    save_figure_atomic(fig, tmp_path / f"fig{suffix}", dpi=30)
    plt.close(fig)
    assert (tmp_path / f"fig{suffix}").read_bytes()[:4] == magic
    assert [p.name for p in tmp_path.iterdir()] == [f"fig{suffix}"]


def test_failed_figure_keeps_the_old_figure(tmp_path, monkeypatch):
    dest = tmp_path / "fig.png"
    dest.write_bytes(b"old figure")
    fig, ax = plt.subplots()

    def interrupted(fname, **kwargs):  # a savefig stopped half-way
        Path(fname).write_bytes(b"\x89PNG half")
        raise KeyboardInterrupt

    monkeypatch.setattr(fig, "savefig", interrupted)
    with pytest.raises(KeyboardInterrupt):
        save_figure_atomic(fig, dest, dpi=30)
    plt.close(fig)
    assert dest.read_bytes() == b"old figure"
    assert [p.name for p in tmp_path.iterdir()] == ["fig.png"]
