"""``fringescan edit``: list, add, undo and clear the edits applied before meshing."""

from __future__ import annotations

import argparse
import json

import pytest


def _cli(argv):
    from fringescan.app import cli, cli_edit

    ap = cli.build_parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    if "edit" not in sub.choices:
        cli_edit.add_commands(sub)
    args = ap.parse_args(argv)
    return args.func(args)


def test_edit_crop_undo_clear(tmp_path, capsys):
    s = tmp_path / "s"
    s.mkdir()
    assert _cli(["edit", str(s)]) == 0
    assert "no edits" in capsys.readouterr().out
    assert _cli(["edit", str(s), "--crop", "0", "0", "1000", "200", "100", "150"]) == 0
    out = capsys.readouterr().out
    assert "0: crop box: centre [0.0, 0.0, 1000.0] mm, size [200.0, 100.0, 150.0] mm" in out
    doc = json.loads((s / "model" / "edits.json").read_text())
    assert doc["units"] == "mm" and doc["edits"][0]["half_size"] == [100.0, 50.0, 75.0]
    assert _cli(["edit", str(s), "--undo"]) == 0
    assert not (s / "model" / "edits.json").exists()
    assert _cli(["edit", str(s), "--undo"]) == 2
    assert "no edit to undo" in capsys.readouterr().err
    assert _cli(["edit", str(s), "--crop", "0", "0", "1000", "200", "-1", "150"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fringescan: error:") and "half_size must be positive" in err
    assert _cli(["edit", str(s), "--crop", "0", "0", "0", "1", "1", "1"]) == 0
    assert _cli(["edit", str(s), "--clear"]) == 0
    assert not (s / "model" / "edits.json").exists()


def test_edit_errors_are_one_line(tmp_path, capsys):
    assert _cli(["edit", str(tmp_path / "none")]) == 2
    assert "no session folder" in capsys.readouterr().err
    s = tmp_path / "s"
    (s / "model").mkdir(parents=True)
    (s / "model" / "edits.json").write_text("{broken")
    assert _cli(["edit", str(s)]) == 2
    assert "cannot read the edits" in capsys.readouterr().err
    (s / "model" / "edits.json").unlink()
    assert _cli(["edit", str(s), "--remove-base-plane"]) == 2
    assert "fringescan stitch" in capsys.readouterr().err  # nothing registered yet


def test_edit_help_states_units(capsys):
    with pytest.raises(SystemExit):
        _cli(["edit", "--help"])
    assert "mm" in capsys.readouterr().out
