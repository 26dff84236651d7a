"""The command line: help for every command, clear errors for bad input."""

from __future__ import annotations

import pytest

from flows.cli import build_parser, main

COMMANDS = [
    "run",
    "evolve",
    "recluster",
    "evaluate",
    "schedule",
    "validate-config",
    "render",
    "archive",
    "robustness",
    "serve",
    "field-sim",
]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    assert "usage: clusterte " + command in capsys.readouterr().out


def test_top_level_help_lists_commands():
    text = build_parser().format_help()
    for command in COMMANDS:
        assert command in text


def test_bad_config_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nrepertoire: {niches: -3}\n")
    assert main(["validate-config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "repertoire.niches" in err


def test_missing_config_file(capsys):
    assert main(["validate-config", "nowhere.yaml"]) == 2
    assert "nowhere.yaml: file not found" in capsys.readouterr().err


def test_archive_rejection_keeps_the_archive(tmp_path, capsys):
    import numpy as np

    from clusterte.archive import ExperienceArchive, experience_frame

    root = tmp_path / "archive"
    archive = ExperienceArchive(root, "rep", 10)
    good = experience_frame(
        "r0", "e0", [1, 2], np.zeros((2, 3)), np.zeros((2, 3)), [0.0, 4.0], "b0", "rep"
    )
    archive.append(good, "b0")
    before = archive.checksum()
    bad = experience_frame(
        "r1", "e1", [1, 99], np.zeros((2, 3)), np.zeros((2, 3)), [0.0, 4.0], "b1", "rep"
    )
    path = tmp_path / "upload.parquet"
    bad.to_parquet(path)
    assert main(["archive", "ingest", str(path), "--root", str(root)]) == 2
    assert "policy_id" in capsys.readouterr().err
    assert ExperienceArchive(root, "rep", 10).checksum() == before
    assert main(["archive", "stats", "--root", str(root)]) == 0
    assert '"n_experiences": 1' in capsys.readouterr().out


def test_archive_needs_a_target(capsys):
    with pytest.raises(SystemExit, match="--root DIR or --config"):
        main(["archive", "stats"])


def test_render_writes_png(tmp_path, repo):
    out = tmp_path / "shot.png"
    assert (
        main(
            [
                "render",
                str(repo / "configs/conditions/lf_missing_ice.yaml"),
                "--policy",
                "3",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert out.stat().st_size > 1000 and out.read_bytes()[:4] == b"\x89PNG"


def test_render_a_list_of_conditions_writes_one_png_each_and_a_sheet(tmp_path, repo):
    out = tmp_path / "renders"
    novel = repo / "configs/conditions/novel.yaml"
    assert (
        main(
            [
                "render",
                str(novel),
                "--out-dir",
                str(out),
                "--config",
                str(repo / "configs/smoke.yaml"),
            ]
        )
        == 0
    )
    names = {p.stem for p in out.glob("*.png")}
    assert names == {
        "missing_diagonal",
        "short_rear_right",
        "passive_front_left_slippery",
        "weak_downhill",
        "all_conditions",
    }
    from PIL import Image

    assert (
        Image.open(out / "all_conditions.png").size[0]
        == 4 * Image.open(out / "weak_downhill.png").size[0]
    )
