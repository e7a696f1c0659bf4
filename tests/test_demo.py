"""The README's main job: ``rayinit demo`` runs end to end and its checks pass."""

from rayinit.cli import main


def test_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), "--views", "8"]) == 0
    printed = capsys.readouterr().out
    assert "OK in" in printed
    assert (out / "sparse" / "0" / "images.bin").is_file()
    # a second run into the same folder refuses to overwrite and leaves the first result
    before = (out / "sparse" / "0" / "images.bin").read_bytes()
    assert main(["demo", "-o", str(out), "--views", "8"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "sparse" / "0" / "images.bin").read_bytes() == before


def test_every_command_has_help(capsys):
    from rayinit.cli import COMMANDS

    for name in COMMANDS:
        try:
            main([name, "--help"])
        except SystemExit as exc:
            assert exc.code == 0
        assert "usage: rayinit " + name in capsys.readouterr().out
