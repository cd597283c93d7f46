"""`zcam resolution` and `zcam analyze` through their argparse registration."""

import argparse
import json
import subprocess
import sys

import pytest

from zcam.rig.cli import analyze, resolution


def run(argv):
    parser = argparse.ArgumentParser()
    parser.add_argument("-q", "--quiet", action="store_true")
    subparsers = parser.add_subparsers(dest="command", required=True)
    resolution.register(subparsers)
    analyze.register(subparsers)
    args = parser.parse_args(argv)
    return args.func(args)


def test_registering_the_commands_imports_no_numerics():
    # `zcam --help` builds every subparser: these two must not pull in numpy's heavy friends.
    code = (
        "import argparse, sys\n"
        "from zcam.rig.cli import analyze, resolution\n"
        "sub = argparse.ArgumentParser().add_subparsers()\n"
        "analyze.register(sub); resolution.register(sub)\n"
        "print(sorted(m for m in ('matplotlib', 'scipy', 'numpy', 'zcam.recon') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_every_option_states_its_default_in_help():
    parser = argparse.ArgumentParser()
    subparsers = parser.add_subparsers(dest="command")
    resolution.register(subparsers)
    analyze.register(subparsers)
    for command in ("resolution", "analyze"):
        for action in subparsers.choices[command]._actions:
            if action.option_strings and action.dest != "help":
                assert "default" in action.help or "required" in action.help, action.dest


def test_resolution_json_matches_hand_values(capsys):
    run(
        [
            "resolution",
            "--mask-radius-mm",
            "2",
            "--pixel-pitch-mm",
            "0.0768",
            "--gap-mm",
            "8",
            "--depth-mm",
            "20",
            "--target-lateral-um",
            "100",
            "--json",
        ]
    )
    result = json.loads(capsys.readouterr().out)
    assert result["delta_p"]["value"] == pytest.approx(0.0096)
    assert result["depths"][0]["axial"]["um"] == pytest.approx(1920.0)
    assert result["target_lateral"]["holds_within_depth_mm"] == pytest.approx(0.1 / 0.0096)


def test_resolution_from_the_bundled_profile(capsys):
    run(["resolution", "--profile", "sim"])
    text = capsys.readouterr().out
    # sim: mseq-2-8 at 0.03 mm (R_m = 127.5·√2·0.03 mm), Δp = 0.0768 mm, far gap 10 mm.
    assert "δ_p = Δp/D = 0.00768" in text
    assert "lateral δx = δ_p·z = 38.4 µm" in text  # z = 5 mm


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["resolution", "--pixel-pitch-mm", "0.01", "--gap-mm", "5"], "--mask-radius-mm"),
        (
            ["resolution", "--mask-radius-mm", "1", "--pixel-pitch-mm", "0.01", "--gap-mm", "-5"],
            "--gap-mm",
        ),
        (
            [
                "resolution",
                "--mask-radius-mm",
                "1",
                "--pixel-pitch-mm",
                "0.01",
                "--gap-mm",
                "5",
                "--depth-mm",
                "0",
            ],
            "--depth-mm",
        ),
        (["analyze", "--out", "x", "--planes", "0"], "--planes"),
        (["analyze", "--out", "x", "--mask", "pinhole@abc"], "--mask"),
    ],
)
def test_bad_options_raise_value_error_naming_them(argv, option):
    with pytest.raises(ValueError, match=option):
        run(argv)


@pytest.mark.slow
def test_analyze_small_profile_writes_figures_and_json(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("ZCAM_CACHE_DIR", str(tmp_path / "cache"))
    profile = tmp_path / "small.toml"
    profile.write_text(
        "[sensor]\npixel_pitch_mm = 0.0768\nshape = [24, 32]\n"
        "[plan]\ngap_near_mm = 5.0\ngap_far_mm = 10.0\nn_positions = 12\n"
        "[recon]\ndepth_near_mm = 5.0\ndepth_far_mm = 10.0\n",
        encoding="utf-8",
    )
    out = tmp_path / "out"
    run(
        [
            "-q",
            "analyze",
            "--profile",
            str(profile),
            "--mask",
            "stereo",
            "--planes",
            "3",
            "--out",
            str(out),
            "--json",
        ]
    )
    printed = json.loads(capsys.readouterr().out)
    written = json.loads((out / "analysis.json").read_text())
    assert printed == written
    numbers = written["masks"]["stereo"]
    assert written["grid"]["kernel"] == [23, 47, 63]
    assert numbers["support_radius_mm"] == pytest.approx((0.55**2 + 0.05**2) ** 0.5)
    assert numbers["bounds"]["delta_p"]["value"] == pytest.approx(0.00768)
    cover = numbers["coverage"]["fractions"]
    assert cover["single"] <= cover["evenly_3"] <= cover["full"]
    for name in ("stereo_fig3.png", "stereo_fig4.png", "coverage.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"


def test_analyze_out_that_is_a_file_is_refused_before_any_work(tmp_path):
    existing = tmp_path / "notes.png"
    existing.write_bytes(b"precious")
    with pytest.raises(ValueError, match=r"--out .*got a file"):
        run(["analyze", "--mask", "no-such-mask", "--out", str(existing)])
    assert existing.read_bytes() == b"precious"


def test_resolution_option_overrides_the_profile_and_zero_is_refused():
    with pytest.raises(ValueError, match="--gap-mm: expected a finite value > 0"):
        run(["resolution", "--profile", "sim", "--gap-mm", "0"])
