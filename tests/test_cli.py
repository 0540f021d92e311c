"""The ``bsm-ml`` command itself: a fast start and one-line errors for bad configs."""

import subprocess
import sys

import pytest

from bsm_ml.cli import main

HEAVY = ("galsim", "pandas", "scipy", "torch", "sklearn", "dask", "astropy", "matplotlib")


def test_help_imports_no_heavy_module():
    code = ("import sys\nfrom bsm_ml.cli import main\ntry:\n    main(['--help'])\n"
            "except SystemExit:\n    pass\n"
            f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"
    assert "metadetect" in out and "experiment" in out  # every verb is listed


@pytest.mark.parametrize("text, message", [
    ("step: abc\n", "step must be float, got 'abc'"),
    ("cell_size: big\n", "cell_size must be int"),
    ("- 1\n- 2\n", "must be a mapping"),
    ("detect: {thresh: high}\n", "detect: thresh must be float"),
    ("step: [0.01\n", "not valid YAML"),
    ("colour: red\n", "unknown key"),
])
def test_bad_metadetect_config_is_a_one_line_error(tmp_path, capsys, text, message):
    cfg = tmp_path / "md.yaml"
    cfg.write_text(text)
    (tmp_path / "e.fits").write_bytes(b"")
    assert main(["metadetect", str(tmp_path / "e.fits"), "-o", str(tmp_path / "out"),
                 "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_warnings_print_as_one_line_without_the_library_source(tmp_path, monkeypatch, capsys):
    """A verb's warning (e.g. an image that is not sky-subtracted) is one "warning: ..." line,
    not Python's "file.py:49: UserWarning: ..." plus the library's source line."""
    import warnings

    from bsm_ml import cli

    (tmp_path / "warning_verb.py").write_text(
        "import warnings\n"
        "def add_arguments(p):\n    pass\n"
        "def run(args):\n"
        "    warnings.warn('e1: the image does not\\n   look sky-subtracted', UserWarning)\n"
        "    return 0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(cli.COMMANDS, "warner", ("warning_verb", "warns"))
    before = warnings.showwarning
    assert main(["warner"]) == 0
    assert capsys.readouterr().err == "warning: e1: the image does not look sky-subtracted\n"
    assert warnings.showwarning is before
