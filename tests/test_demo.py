"""The README's main job: ``rayinit demo`` runs end to end and its checks pass."""

import pytest

from rayinit.cli import main
from rayinit.models.loading import WEIGHTS_DIR


def test_demo_end_to_end(tmp_path, capsys):
    if not (WEIGHTS_DIR / "default.safetensors").is_file():
        pytest.fail("the shipped model rayinit/weights/default.safetensors is missing")
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "rotation@15 100%" in printed and "OK in" in printed
    for case in ("sfm_case", "fallback_case"):
        assert (out / case / "sparse" / "0" / "images.bin").is_file()
        assert (out / case / "transforms.json").is_file()
    # a second run into the same folder refuses to overwrite and leaves the first result
    before = (out / "sfm_case" / "sparse" / "0" / "images.bin").read_bytes()
    assert main(["demo", "-o", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "sfm_case" / "sparse" / "0" / "images.bin").read_bytes() == before


def test_every_command_has_help(capsys):
    from rayinit.cli import COMMANDS

    for name in COMMANDS:
        try:
            main([name, "--help"])
        except SystemExit as exc:
            assert exc.code == 0
        assert "usage: rayinit " + name in capsys.readouterr().out
